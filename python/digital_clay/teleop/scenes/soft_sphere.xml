<!-- A compliant ball under the carriage: a 50 mm sphere on the floor, softer than the soft
     block (contact as in soft_block.xml); the pins over its cap see a dome, the corner pins
     nothing. ~100 N/m under the middle pin, less on the flanks. -->
<mujoco model="soft_sphere">
  <worldbody>
    <geom name="floor" type="plane" size="0.2 0.2 0.01" rgba="0.75 0.75 0.72 1"/>
    <geom name="object" type="sphere" size="0.025" pos="0 0 0.025" rgba="0.35 0.65 0.45 1"
          friction="0.05 0.005 0.0001" solref="-3300 -115" solimp="0.03 0.03 0.001"/>
  </worldbody>
</mujoco>
