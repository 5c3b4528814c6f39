<!-- A soft block under the carriage: a 60 x 60 x 30 mm box fixed to the floor whose contact is
     a spring (MuJoCo's direct solref: stiffness and damping of the penetration's reference
     acceleration, critically damped so that a pin settles on it within ~0.15 s; the impedance
     is held constant over the penetration). Its effective stiffness under each avatar pin is
     measured in the scene by a probe (docs/teleoperation.md): ~210 N/m. -->
<mujoco model="soft_block">
  <worldbody>
    <geom name="floor" type="plane" size="0.2 0.2 0.01" rgba="0.75 0.75 0.72 1"/>
    <geom name="object" type="box" size="0.03 0.03 0.015" pos="0 0 0.015" rgba="0.85 0.45 0.35 1"
          friction="0.05 0.005 0.0001" solref="-1800 -85" solimp="0.03 0.03 0.001"/>
  </worldbody>
</mujoco>
