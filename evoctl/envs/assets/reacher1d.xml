<!-- Reacher 1D, appendix E.2 of the EvoControl paper. Typos fixed: <mujoCo> -> <mujoco>, ctrllrange -> ctrlrange,
     light diffuse given three components, sideE given a non-degenerate fromto (it was a zero-length capsule),
     root fromto given its sixth coordinate.
     Added: ls_iterations="4". MJX runs its line search as a fixed-length scan (no early exit under vmap), so the
     default 50 iterations dominate every step on a GPU (docs/performance.md); this model's line search converges in at most
     2, and trajectories with 4 are bitwise those with 50 (tests/test_envs.py checks it).
     Added: iterations="1". With more than one, MJX runs the solver as a while loop whose batched condition makes the
     GPU wait for the host after every iteration; the model's dofs are decoupled (diagonal mass matrix, one limit per
     dof), so the first Newton step with its exact line search is already the minimum, and trajectories with 1 are
     bitwise those with MuJoCo's default of 100 (tested too).
     Added: jacobian="sparse". At this size MJX would pick the dense mass matrix and factor it with a batched
     Cholesky and two triangular solves every step (cuSOLVER on a GPU: a large share of an ES generation's GPU
     time); sparse, it uses plain array ops (MuJoCo itself always factors it sparse). A different rounding, not a
     different model: against MuJoCo's own float64 trajectories both deviate by at most 1.3e-4 rad over 32 bang-bang
     episodes, and from each other by 4e-6 (tested). -->
<mujoco model="reacher_1d">
  <compiler angle="radian" inertiafromgeom="true"/>
  <default>
    <joint armature="1" damping="1.0" limited="true"/>
    <geom conaffinity="0" contype="0" friction="1 0.1 0.1" rgba="0.4 0.33 0.26 1.0"/>
  </default>
  <option gravity="0 0 0" timestep="0.002" iterations="1" ls_iterations="4" jacobian="sparse"/>
  <custom>
    <!-- brax custom params -->
    <numeric data="0 0.1 -0.1" name="init_qpos"/>
    <numeric data="1000 1000" name="constraint_stiffness"/>
    <numeric data="1000" name="constraint_limit_stiffness"/>
    <numeric data="3 0.1" name="constraint_vel_damping"/>
    <numeric data="0.1" name="constraint_ang_damping"/>
    <numeric data="0.0" name="ang_damping"/>
    <numeric data="0" name="spring_mass_scale"/>
    <numeric data="1" name="spring_inertia_scale"/>
    <numeric data="5" name="solver_maxls"/>
  </custom>
  <worldbody>
    <light diffuse=".5 .5 .5" pos="0 0 3" dir="0 0 -1"/>
    <!-- Arena -->
    <geom conaffinity="0" contype="0" name="ground" pos="0 0 0" size="1 1 10" type="plane" rgba="1 1 1 1"/>
    <geom conaffinity="0" fromto="-3 -3 .01 3 -3 .01" name="sideS" size=".02" type="capsule"/>
    <geom conaffinity="0" fromto="3 -3 .01 3 3 .01" name="sideE" size=".02" type="capsule"/>
    <geom conaffinity="0" fromto="-3 3 .01 3 3 .01" name="sideN" size=".02" type="capsule"/>
    <geom conaffinity="0" fromto="-3 -3 .01 -3 3 .01" name="sideW" size=".02" type="capsule"/>
    <!-- Arm -->
    <geom conaffinity="0" contype="0" fromto="0 0 0 0 0 0.02" name="root" size=".011" type="capsule"/>
    <body name="body0" pos="0 0 0.01">
      <joint axis="0 0 1" limited="true" name="joint0" pos="0 0 0" type="hinge" range="-3.13 3.13"/>
      <geom fromto="0 0 0 0.2 0 0" name="link0" size=".01" type="capsule"/>
      <body name="fingertip" pos="0.11 0 0">
        <geom name="fingertip" pos="0 0 0" size=".01" type="sphere"/>
      </body>
    </body>
    <!-- Target -->
    <body name="target" pos="0 0 0.01">
      <joint armature="0" axis="1 0 0" damping="0" limited="true" name="target_x" pos="0 0 0" range="-2 .2" stiffness="0" type="slide"/>
      <joint armature="0" axis="0 1 0" damping="0" limited="true" name="target_y" pos="0 0 0" range="-2 .2" stiffness="0" type="slide"/>
      <geom conaffinity="0" contype="0" name="target" pos="0 0 0" size=".009" type="sphere"/>
    </body>
  </worldbody>
  <actuator>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="200.0" joint="joint0"/>
  </actuator>
</mujoco>
