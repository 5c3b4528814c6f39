<!-- An object that moves when pushed: a 60 x 60 mm lid on a hinge along its back edge, held
     open at about 23 degrees by a spring on the hinge against its weight and resting on a stop when closed. Pressing the
     pins into it closes it; letting go lets it open again. -->
<mujoco model="hinged_lid">
  <compiler angle="radian"/>
  <worldbody>
    <geom name="floor" type="plane" size="0.2 0.2 0.01" rgba="0.75 0.75 0.72 1"/>
    <geom name="base" type="box" size="0.035 0.035 0.01" pos="0 0 0.01" rgba="0.5 0.45 0.4 1"/>
    <body name="object" pos="0 0.03 0.022">
      <joint name="hinge" type="hinge" axis="1 0 0" range="-0.6 0" stiffness="0.15" springref="-0.5"
             damping="0.002" limited="true"/>
      <geom name="lid" friction="0.05 0.005 0.0001" type="box" size="0.03 0.03 0.002" pos="0 -0.03 0" mass="0.02" rgba="0.8 0.65 0.3 1"
            solref="0.002 1"/>
    </body>
  </worldbody>
</mujoco>
