<mujoco model="default">
  <!-- A walled 10 x 8 m room with a handful of boxes and cylinders, like the seed's world. -->
  <option timestep="0.002"/>
  <visual><global offwidth="800" offheight="600"/></visual>
  <default>
    <default class="wall"><geom type="box" rgba="0.75 0.75 0.7 1"/></default>
    <default class="obstacle"><geom rgba="0.8 0.45 0.2 1"/></default>
  </default>
  <worldbody>
    <light pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="6 5 0.1" rgba="0.3 0.3 0.35 1"/>
    <geom name="wall_north" class="wall" pos="0 4.05 0.25" size="5.1 0.05 0.25"/>
    <geom name="wall_south" class="wall" pos="0 -4.05 0.25" size="5.1 0.05 0.25"/>
    <geom name="wall_east" class="wall" pos="5.05 0 0.25" size="0.05 4.0 0.25"/>
    <geom name="wall_west" class="wall" pos="-5.05 0 0.25" size="0.05 4.0 0.25"/>
    <geom name="box_ne" class="obstacle" type="box" pos="2.6 2.4 0.3" size="0.4 0.3 0.3" euler="0 0 20"/>
    <geom name="box_nw" class="obstacle" type="box" pos="-3.4 2.6 0.3" size="0.3 0.5 0.3"/>
    <geom name="box_se" class="obstacle" type="box" pos="3.4 -2.8 0.3" size="0.5 0.25 0.3"/>
    <geom name="box_s" class="obstacle" type="box" pos="-0.6 -3.3 0.3" size="0.25 0.25 0.3" euler="0 0 45"/>
    <geom name="cylinder_sw" class="obstacle" type="cylinder" pos="-3.0 -2.6 0.3" size="0.3 0.3"/>
    <geom name="cylinder_n" class="obstacle" type="cylinder" pos="0.4 3.3 0.3" size="0.25 0.3"/>
    <geom name="cylinder_w" class="obstacle" type="cylinder" pos="-4.2 0.0 0.3" size="0.2 0.3"/>
    <site name="spawn" pos="0 0 0" euler="0 0 0"/>
  </worldbody>
</mujoco>
