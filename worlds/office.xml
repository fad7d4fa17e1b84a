<mujoco model="office">
  <!-- A 16 x 12 m office floor: six rooms (3 x 2) joined by 1 m doors, with desks, cabinets
       and pillars. Generated once; edit freely, duckiesim reads it like any MJCF world. -->
  <option timestep="0.002"/>
  <default>
    <default class="wall"><geom type="box" rgba="0.75 0.75 0.7 1"/></default>
    <default class="obstacle"><geom rgba="0.8 0.45 0.2 1"/></default>
  </default>
  <worldbody>
    <light pos="0 0 8" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="9 7 0.1" rgba="0.3 0.3 0.35 1"/>
    <geom name="outer_n" class="wall" pos="0 6.05 0.25" size="8.1 0.05 0.25"/>
    <geom name="outer_s" class="wall" pos="0 -6.05 0.25" size="8.1 0.05 0.25"/>
    <geom name="outer_e" class="wall" pos="8.05 0 0.25" size="0.05 6 0.25"/>
    <geom name="outer_w" class="wall" pos="-8.05 0 0.25" size="0.05 6 0.25"/>
    <geom name="inner_v0_0" class="wall" pos="-2.667 -4.75 0.25" size="0.05 1.25 0.25"/>
    <geom name="inner_v0_1" class="wall" pos="-2.667 0 0.25" size="0.05 2.5 0.25"/>
    <geom name="inner_v0_2" class="wall" pos="-2.667 4.75 0.25" size="0.05 1.25 0.25"/>
    <geom name="inner_v1_0" class="wall" pos="2.667 -4.75 0.25" size="0.05 1.25 0.25"/>
    <geom name="inner_v1_1" class="wall" pos="2.667 0 0.25" size="0.05 2.5 0.25"/>
    <geom name="inner_v1_2" class="wall" pos="2.667 4.75 0.25" size="0.05 1.25 0.25"/>
    <geom name="inner_h_0" class="wall" pos="-6.9 0 0.25" size="1.1 0.05 0.25"/>
    <geom name="inner_h_1" class="wall" pos="-2.65 0 0.25" size="2.15 0.05 0.25"/>
    <geom name="inner_h_2" class="wall" pos="2.65 0 0.25" size="2.15 0.05 0.25"/>
    <geom name="inner_h_3" class="wall" pos="6.9 0 0.25" size="1.1 0.05 0.25"/>
    <geom name="desk_0" class="obstacle" type="box" pos="-6.6 4.8 0.3" size="0.6 0.3 0.3" euler="0 0 0"/>
    <geom name="desk_1" class="obstacle" type="box" pos="-4.2 4.9 0.3" size="0.5 0.3 0.3" euler="0 0 0"/>
    <geom name="pillar_2" class="obstacle" type="cylinder" pos="-5.4 2.0 0.3" size="0.25 0.3"/>
    <geom name="desk_3" class="obstacle" type="box" pos="-7.3 1.5 0.3" size="0.3 0.6 0.3" euler="0 0 0"/>
    <geom name="desk_4" class="obstacle" type="box" pos="-1.0 5.2 0.3" size="0.7 0.35 0.3" euler="0 0 0"/>
    <geom name="desk_5" class="obstacle" type="box" pos="1.2 5.2 0.3" size="0.7 0.35 0.3" euler="0 0 0"/>
    <geom name="pillar_6" class="obstacle" type="cylinder" pos="0.0 2.8 0.3" size="0.3 0.3"/>
    <geom name="desk_7" class="obstacle" type="box" pos="1.8 1.0 0.3" size="0.4 0.4 0.3" euler="0 0 30"/>
    <geom name="desk_8" class="obstacle" type="box" pos="4.0 4.6 0.3" size="0.5 0.5 0.3" euler="0 0 15"/>
    <geom name="desk_9" class="obstacle" type="box" pos="6.8 5.0 0.3" size="0.5 0.35 0.3" euler="0 0 0"/>
    <geom name="pillar_10" class="obstacle" type="cylinder" pos="6.5 2.0 0.3" size="0.2 0.3"/>
    <geom name="desk_11" class="obstacle" type="box" pos="4.3 1.2 0.3" size="0.6 0.25 0.3" euler="0 0 0"/>
    <geom name="desk_12" class="obstacle" type="box" pos="-6.8 -1.6 0.3" size="0.5 0.3 0.3" euler="0 0 0"/>
    <geom name="pillar_13" class="obstacle" type="cylinder" pos="-4.0 -3.5 0.3" size="0.3 0.3"/>
    <geom name="desk_14" class="obstacle" type="box" pos="-6.6 -5.0 0.3" size="0.6 0.4 0.3" euler="0 0 0"/>
    <geom name="desk_15" class="obstacle" type="box" pos="-4.3 -5.2 0.3" size="0.4 0.3 0.3" euler="0 0 10"/>
    <geom name="desk_16" class="obstacle" type="box" pos="-1.6 -5.1 0.3" size="0.6 0.35 0.3" euler="0 0 0"/>
    <geom name="pillar_17" class="obstacle" type="cylinder" pos="1.8 -2.0 0.3" size="0.25 0.3"/>
    <geom name="desk_18" class="obstacle" type="box" pos="0.8 -5.2 0.3" size="0.5 0.3 0.3" euler="0 0 0"/>
    <geom name="desk_19" class="obstacle" type="box" pos="4.0 -1.5 0.3" size="0.35 0.6 0.3" euler="0 0 0"/>
    <geom name="desk_20" class="obstacle" type="box" pos="6.9 -2.8 0.3" size="0.4 0.8 0.3" euler="0 0 0"/>
    <geom name="pillar_21" class="obstacle" type="cylinder" pos="5.5 -4.6 0.3" size="0.3 0.3"/>
    <geom name="desk_22" class="obstacle" type="box" pos="3.6 -5.1 0.3" size="0.5 0.3 0.3" euler="0 0 25"/>
    <geom name="desk_23" class="obstacle" type="box" pos="7.3 0.6 0.3" size="0.3 0.3 0.3" euler="0 0 0"/>
    <geom name="pillar_24" class="obstacle" type="cylinder" pos="-2.0 1.0 0.3" size="0.15 0.3"/>
    <geom name="pillar_25" class="obstacle" type="cylinder" pos="2.0 -0.8 0.3" size="0.15 0.3"/>
    <site name="spawn" pos="0 -3.0 0" euler="0 0 0"/>
  </worldbody>
</mujoco>
