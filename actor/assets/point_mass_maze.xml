<!-- Point Mass Maze, ExORL's reach_bottom_right task, written for tandem from the published
     description (no package ships the original):
     - dm_control's point_mass.xml (arena ±0.3, slide joints root_x/root_y with range ±.29 and
       damping 1, two fixed tendons driven by motors with gear .1, timestep 0.02), with contacts
       enabled so that the walls act;
     - the four boundary walls and two crossing inner walls maze_x and maze_y (half-length .18) as
       boxes of height .04; between an inner wall's end and the boundary a .12-wide gap joins the
       quadrants;
     - the target (radius .015) in the bottom-right quadrant at (.15, -.15); the task starts the
       mass in the top-left quadrant.
     Our choices where the description is silent: wall thickness .02 (half .01), the floor as a
     visual-only plane (contype 0) so that the resting mass does not rub on it, and the target
     excluded from collisions. Includes resolve against dm_control's suite folder at load time. -->
<mujoco model="point mass maze">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <option timestep="0.02"/>

  <default>
    <joint type="hinge" axis="0 0 1" limited="true" range="-.29 .29" damping="1"/>
    <motor gear=".1" ctrlrange="-1 1" ctrllimited="true"/>
    <default class="wall">
      <geom type="box" material="decoration"/>
    </default>
  </default>

  <worldbody>
    <light name="light" pos="0 0 1"/>
    <camera name="fixed" pos="0 0 .75" quat="1 0 0 0"/>
    <geom name="ground" type="plane" pos="0 0 0" size=".3 .3 .1" material="grid" contype="0" conaffinity="0"/>
    <geom name="wall_x" class="wall" pos="-.31 0 .02" size=".01 .32 .02"/>
    <geom name="wall_y" class="wall" pos="0 -.31 .02" size=".32 .01 .02"/>
    <geom name="wall_neg_x" class="wall" pos=".31 0 .02" size=".01 .32 .02"/>
    <geom name="wall_neg_y" class="wall" pos="0 .31 .02" size=".32 .01 .02"/>
    <geom name="maze_x" class="wall" pos="0 0 .02" size=".18 .01 .02"/>
    <geom name="maze_y" class="wall" pos="0 0 .02" size=".01 .18 .02"/>

    <body name="pointmass" pos="0 0 .01">
      <camera name="cam0" pos="0 -0.3 0.3" xyaxes="1 0 0 0 0.7 0.7"/>
      <joint name="root_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="root_y" type="slide" pos="0 0 0" axis="0 1 0"/>
      <geom name="pointmass" type="sphere" size=".01" material="self" mass=".3"/>
    </body>

    <geom name="target" pos=".15 -.15 .01" material="target" type="sphere" size=".015" contype="0" conaffinity="0"/>
  </worldbody>

  <tendon>
    <fixed name="t1">
      <joint joint="root_x" coef="1"/>
      <joint joint="root_y" coef="0"/>
    </fixed>
    <fixed name="t2">
      <joint joint="root_x" coef="0"/>
      <joint joint="root_y" coef="1"/>
    </fixed>
  </tendon>

  <actuator>
    <motor name="t1" tendon="t1"/>
    <motor name="t2" tendon="t2"/>
  </actuator>
</mujoco>
