<!-- Static part of the planar four-bar model (pipeline/mjcf.py adds the design-dependent bodies,
     the loop-closing <connect>, the crank drive and the start keyframe).

     Settings measured in shared/notes/mujoco.md:
     * RK4 at dt = 2 ms, gravity off: a kinematic check, no load. RK4 costs about 3x implicitfast per
       step but its loop gap is 50-200x smaller (1e-5 vs 6e-8 of the linkage size over a turn).
     * No collisions (contype = conaffinity = 0): the crossed assembly mode and folding poses would
       otherwise bring links into contact (pitfall P15).
     * Equality solref 0.004 (>= 2 dt, else refsafe clamps it) and a stiff solimp (impedance 0.9999: the loop
       acceleration is met to 1e-4); the default
       solref 0.02 is 5-20x less accurate (pitfall P8). The solimp width (3rd number) is a length;
       the generator rescales it to the linkage size.
     Open a generated file in the viewer: python -m mujoco.viewer, option mjcf=FILE (two dashes) -->
<mujoco model="fourbar">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="RK4" gravity="0 0 0">
    <flag contact="disable"/>
  </option>
  <size memory="1M"/>

  <visual>
    <global azimuth="90" elevation="-89"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
    <scale framelength="0.4" framewidth="0.04" jointlength="0.4" jointwidth="0.1" constraint="0.1"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.92 0.92 0.92" rgb2="0.85 0.85 0.85"/>
    <material name="grid" texture="grid" texrepeat="8 8" texuniform="false" reflectance="0"/>
    <material name="crank" rgba="0.85 0.33 0.10 1"/>
    <material name="coupler" rgba="0.20 0.45 0.80 1"/>
    <material name="follower" rgba="0.30 0.65 0.30 1"/>
    <material name="ground" rgba="0.30 0.30 0.30 1"/>
  </asset>

  <default>
    <geom contype="0" conaffinity="0" density="1000"/>
    <joint type="hinge" axis="0 0 1" damping="0" armature="0"/>
    <site size="0.01" rgba="0.9 0.1 0.1 1"/>
    <equality solref="0.004 1" solimp="0.9999 0.9999 0.001 0.5 2"/>
  </default>

  <worldbody>
    <!-- the drawing plane (visual only); the generator sets its size and height -->
    <geom name="floor" type="plane" size="1 1 0.1" material="grid" pos="0 0 -0.05"/>
  </worldbody>
</mujoco>
