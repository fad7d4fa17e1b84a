<mujoco model="corridor">
  <!-- An 80 m x 2 m corridor with blank walls: from its middle the end walls are 40 m away,
       beyond the laser's 30 m, so nothing constrains a pose along the axis. -->
  <option timestep="0.002"/>
  <default>
    <default class="wall"><geom type="box" rgba="0.75 0.75 0.7 1"/></default>
  </default>
  <worldbody>
    <light pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="41 2 0.1" rgba="0.3 0.3 0.35 1"/>
    <geom name="wall_north" class="wall" pos="0 1.05 0.25" size="40.1 0.05 0.25"/>
    <geom name="wall_south" class="wall" pos="0 -1.05 0.25" size="40.1 0.05 0.25"/>
    <geom name="wall_east" class="wall" pos="40.05 0 0.25" size="0.05 1.0 0.25"/>
    <geom name="wall_west" class="wall" pos="-40.05 0 0.25" size="0.05 1.0 0.25"/>
    <site name="spawn" pos="-6 0 0" euler="0 0 0"/>
  </worldbody>
</mujoco>
