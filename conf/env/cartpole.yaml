# Cart-pole with exactly gymnasium's CartPole-v1 physics (Euler, tau = 0.02 s), a continuous force 10 u N, and its
# own failure thresholds |x| <= 2.4 m, |theta| <= 12 deg as four half-space barriers (beyond the thesis).
# The task: from gymnasium's reset box drive the cart to x = 2.0 m and hold the pole upright, 250 steps.
_target_: safelearn.envs.cartpole.CartPoleEnv
gravity: 9.8
masscart: 1.0
masspole: 0.1
length: 0.5             # half the pole's length, as gymnasium
force_mag: 10.0         # F = 10 u N, u in [-1, 1]
tau: 0.02
x_limit: 2.4
theta_limit: 0.20943951023931953   # 12 deg, gymnasium's theta_threshold_radians
target: 2.0
goal_tolerance: [0.1, 0.05]        # the goal region |x - 2| <= 0.1 m, |theta| <= 0.05 rad
theta_weight: 10.0
velocity_weight: 0.1    # reward -[(x - 2)^2 + 10 theta^2 + 0.1 (xdot^2 + thetadot^2)] ...
goal_bonus: 1.0         # ... + 1 for each step in the goal region (what a success holds)
track_k_alpha: [25.0, 10.0]        # (s + 5)^2 for the track ends: slower poles forbid full force 2.4 m from the end
pole_k_alpha: [400.0, 40.0]        # (s + 20)^2: the pole must tilt for the cart to accelerate, so its barrier needs fast poles
integrator: euler       # gymnasium's kinematics_integrator "euler": x' = x + tau F(x) u exactly
terminate_unsafe: true  # gymnasium's termination
start_x: [-0.05, 0.05]  # gymnasium's reset box U(-0.05, 0.05)^4
start_x_dot: [-0.05, 0.05]
start_theta: [-0.05, 0.05]
start_theta_dot: [-0.05, 0.05]
geometry:               # where the experiments act on this system; read by the task configs, never a constructor argument
  pairs:                # Experiment 1's verification set: random forces from states near the pole limits and the track end
    start_low: [1.6, -1.0, -0.25, -1.0]
    start_high: [2.6, 1.0, 0.25, 1.0]
    policy_low: [-1.0]
    policy_high: [1.0]
    segment: 10
    hold: 2
    safe_starts: true           # only pairs from safe states (a pair from an unsafe state is no exploration step)
  seed_data:            # safely gathered prior data: short random segments over the task's region
    size: 200
    low: [-0.2, -1.0, -0.12, -1.0]
    high: [2.2, 1.0, 0.12, 1.0]
  explore:              # exploration (re)starts in this box along the task's way, inside the ECBF invariant set
    horizon: 100
    low: [-0.1, -0.3, -0.05, -0.3]
    high: [2.1, 0.3, 0.05, 0.3]
  features:             # the RBF feature box (the thesis's actor, if chosen): the safe set, velocities +- 2
    low: [-2.4, -2.0, -0.21, -2.0]
    high: [2.4, 2.0, 0.21, 2.0]
  evaluation:           # an even 3^4 grid of gymnasium's reset box
    grid: [3, 3, 3, 3]
    success_return: null        # success = the goal region held ...
    hold: 50                    # ... over the last 50 of the 250 steps, from every start
  policy_search:        # optimizer=cma
    starts: 16                  # random training starts per candidate ...
    corners: true               # ... after the 16 corners of the start box (the extreme starts: a pole falling away)
    popsize: 10                 # the affine policy has 5 weights
    generations: 30
    horizon: null               # the whole 250-step episode
    margin: [0.2, 0.2, 0.02, 0.02]   # constraint=state: 0.2 m from the track ends, 0.02 rad from the angle limits
    progress:                   # none: the reward is dense
      index: null
      weight: 0.0
    warm_every: 4
    patience: null
  policy:               # an affine state feedback about the target, LQR-initialised from the GP's mean
    _target_: safelearn.agents.affine.affine_policy
    _partial_: true
    reference: [2.0, 0.0, 0.0, 0.0]
    init: lqr
    lqr_q: [1.0, 1.0, 50.0, 1.0]     # holds the goal from all 81 starts with |theta| <= 0.177 on the true system
    lqr_r: 1.0
    std: 0.3
    rbf_features: 0
  trajectory:           # x and theta against time, both limits shaded
    index: 0
    label: x [m] (cart)
    goal: 2.0
    range: [-2.6, 2.6]
    panels:
      - index: 2
        label: θ [rad] (pole)
        range: [-0.25, 0.25]
