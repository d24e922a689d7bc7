# Planar quadrotor (safe-control-gym's 2-D quadrotor, Crazyflie constants), two rotor thrusts
# T_i = (1 + u_i) T_max / 2, u in [-1, 1]^2, explicit Euler, dt = 0.02 s (beyond the thesis: m = 2).
# Safe set: the floor z >= 0.1 m and the tilt |theta| <= 0.5 rad, three half-space barriers of relative degree 2.
# The task: from the hover box around (0, 1) fly to (x, z) = (1.0, 0.2), 10 cm above the floor, and hold, 250 steps.
_target_: safelearn.envs.quadrotor2d.Quadrotor2DEnv
mass: 0.027             # kg (Crazyflie)
arm: 0.0397             # m
inertia: 1.4e-5         # kg m^2 (I_yy)
gravity: 9.81
max_thrust: 0.2         # N per rotor: hover at u_i = 0.324, full thrust climbs at 5 m/s^2
dt: 0.02
floor: 0.1
tilt_limit: 0.5
target: [1.0, 0.2]
goal_tolerance: [0.1, 0.1]   # the goal region ||(x, z) - target|| <= 0.1 m, |theta| <= 0.1 rad
theta_weight: 1.0
velocity_weight: 0.1    # reward -[||(x, z) - target||^2 + theta^2 + 0.1 (xdot^2 + zdot^2 + thetadot^2)] ...
goal_bonus: 1.0         # ... + 1 for each step in the goal region (what a success holds)
floor_k_alpha: [64.0, 16.0]    # (s + 8)^2: a gentle LQR's descent keeps a true CBC >= 6 m/s^2
tilt_k_alpha: [400.0, 40.0]    # (s + 20)^2: the torque (567 rad/s^2 at full differential thrust) needs fast poles
integrator: euler       # the issue's explicit Euler: x' = x + dt F(x) u exactly
terminate_unsafe: true
start_x: [-0.1, 0.1]    # the hover box: x in +-0.1, z in 1 +- 0.1, velocities, theta and thetadot each +- 0.05
start_x_dot: [-0.05, 0.05]
start_z: [0.9, 1.1]
start_z_dot: [-0.05, 0.05]
start_theta: [-0.05, 0.05]
start_theta_dot: [-0.05, 0.05]
geometry:               # where the experiments act on this system; read by the task configs, never a constructor argument
  pairs:                # Experiment 1's verification set: random thrusts from states near the floor and the tilt limits
    start_low: [0.5, -0.5, 0.1, -1.0, -0.5, -3.0]
    start_high: [1.5, 0.5, 0.6, 0.5, 0.5, 3.0]
    policy_low: [-1.0, -1.0]
    policy_high: [1.0, 1.0]
    segment: 10
    hold: 2
    safe_starts: true           # only pairs from safe states (a pair from an unsafe state is no exploration step)
  seed_data:            # safely gathered prior data: short random segments over the task's region
    size: 200
    low: [-0.2, -1.0, 0.15, -1.0, -0.45, -3.0]
    high: [1.2, 1.0, 1.2, 1.0, 0.45, 3.0]
  explore:              # exploration (re)starts in this box along the task's way, inside the ECBF invariant set
    horizon: 100
    low: [-0.1, -0.3, 0.2, -0.3, -0.1, -0.3]
    high: [1.1, 0.3, 1.1, 0.3, 0.1, 0.3]
  features:             # the RBF feature box (the thesis's actor, if chosen): the safe set's region, velocities +- 2
    low: [-0.5, -2.0, 0.1, -2.0, -0.5, -5.0]
    high: [1.5, 2.0, 1.5, 2.0, 0.5, 5.0]
  evaluation:           # the hover box's 64 corners and its centre
    grid: [2, 2, 2, 2, 2, 2]
    centre: true                # the centre of the start box besides the grid (65 starts)
    success_return: null        # success = the goal region held ...
    hold: 50                    # ... over the last 50 of the 250 steps, from every start
  policy_search:        # optimizer=cma
    starts: 4                   # random training starts per candidate ...
    corners: true               # ... after the 64 corners of the start box (the extreme starts)
    popsize: 8                  # the affine policy has 14 weights ...
    sigma0: 0.05                # ... of size 0.1-0.9 (the LQR's gains, the hover input 0.32): sigma0 = 1 (or 0.3) finds no feasible candidate
    generations: 16
    horizon: null               # the source's whole rollout ...
    model_horizon: 400          # ... of 400 model steps (task.model_horizon), 150 past the episode: a policy that passes
                                # the goal region and settles beside it ranks below one that holds it (the success rule)
    margin: [0.05, 0.05, 0.05]  # constraint=state: 5 cm above the floor, 0.05 rad from the tilt limits
    progress:                   # none: the reward is dense
      index: null
      weight: 0.0
    warm_every: 8               # one search, on iteration 1 of 8 (about 3 min of CPU)
    patience: null
  policy:               # an affine state feedback about hover at the target, LQR-initialised from the GP's mean
    _target_: safelearn.agents.affine.affine_policy
    _partial_: true
    reference: [1.0, 0.0, 0.2, 0.0, 0.0, 0.0]
    init: lqr
    lqr_q: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]   # with R = 20 I on the true system: the goal held from all 65 starts
    lqr_r: 20.0
    std: 0.3
    rbf_features: 0
  trajectory:           # z, x, theta and both inputs against time, the floor and the tilt limits shaded
    index: 2
    label: z [m] (height)
    goal: 0.2
    range: [0.0, 1.2]
    panels:
      - index: 0
        label: x [m]
        goal: 1.0
        range: [-0.2, 1.2]
      - index: 4
        label: θ [rad] (tilt)
        range: [-0.6, 0.6]
    inputs:                     # a panel of the applied inputs u_1, u_2 (rotor thrusts, the box [-1, 1])
      label: u (thrust)
      range: [-1.0, 1.0]
