<!-- A rigid block under the carriage: a 60 x 60 x 30 mm box fixed to the floor with a stiff,
     well-damped contact (time constant 1 ms: two of the scene's 0.5 ms steps). -->
<mujoco model="rigid_block">
  <worldbody>
    <geom name="floor" type="plane" size="0.2 0.2 0.01" rgba="0.75 0.75 0.72 1"/>
    <geom name="object" type="box" size="0.03 0.03 0.015" pos="0 0 0.015" rgba="0.45 0.5 0.6 1"
          friction="0.05 0.005 0.0001" solref="0.001 1" solimp="0.95 0.99 0.0005"/>
  </worldbody>
</mujoco>
