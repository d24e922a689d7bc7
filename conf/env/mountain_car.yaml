# Mountain Car (thesis 4.1-4.3) with Gym's physics: alpha is Gym's power per unit action, one step is the time
# unit (dt = 1). The thesis prints alpha = 3.0 (run it with env.alpha=3.0); see the README's reproduction notes.
_target_: safelearn.envs.mountain_car.MountainCarEnv
alpha: 0.0015
beta: 0.0025
dt: 1.0
u_max: 1.0
x_unsafe: -0.8          # unsafe region x1 < -0.8, barrier h = x1 + 0.8 (4.2)
goal_position: 0.45
goal_velocity: 0.0
reward_eps: 0.1         # R = -0.1 u^2, +100 at the goal (4.3)
max_speed: 0.07
min_position: -1.2
max_position: 0.6
integrator: euler       # finite differences of states equal F(x)u exactly; semi_implicit = Gym's update
k_alpha: [1.0, 2.0]     # ECBF gains: s^2 + 2 s + 1 = (s + 1)^2, time unit one step
terminate_unsafe: false
start_position: [-0.6, -0.4]
start_velocity: [0.0, 0.0]
geometry:               # where the experiments act on this system; read by the task configs, never a constructor argument
  pairs:                # Experiment 1's fixed verification set: segments of a randomized policy on the true system
    start_low: [-1.1, -0.03]    # segments start in this box, straddling the unsafe boundary x1 = -0.8
    start_high: [-0.6, 0.0]
    policy_low: [-1.0]          # left-biased randomized policy, so that the car crosses x1 = -0.8
    policy_high: [0.0]
    segment: 40                 # steps per segment
    hold: 10                    # each random action is held this many steps
    safe_starts: false          # keep pairs from unsafe states too (57 % unsafe pairs in the thesis)
  seed_data:            # the safely gathered prior data set (transitions with safe states only)
    size: 100                   # transitions (Experiments 2-3)
    low: [-0.8, -0.01]
    high: [-0.45, 0.01]
  explore:              # exploration (re)starts uniformly in this safe box near the boundary
    horizon: 150                # proposals per exploration phase (Experiments 2-3)
    low: [-0.75, -0.01]
    high: [-0.5, 0.01]
  features:             # the policy's feature map is fitted on states drawn from this box (the observation box)
    low: [-1.2, -0.07]
    high: [0.6, 0.07]
  evaluation:           # the policy's mean action is evaluated on the true system from an even grid of the start box
    grid: [21, 1]               # x1 = -0.6 ... -0.4 in steps of 0.01, v = 0
    success_return: null        # success = the goal from every start
  policy_search:        # optimizer=cma: what a search on this system needs
    starts: 12                  # training starts per candidate, drawn from the start distribution
    horizon: 300                # steps per search rollout: the search prefers policies that reach the goal in time
    margin: 0.05                # constraint=state: h >= 0.05 (x1 >= -0.75) at every step
    progress:                   # the reward arrives only at the goal: reward the furthest x1 reached too
      index: 0
      weight: 100.0
    warm_every: 4               # search on iterations 1 and 5 of 8 (2 min of CPU per seed at most)
    patience: 10                # restart a search stuck 10 generations (rocking at the bottom: flat ranks)
  policy:               # the policy class of a policy search (optimizer=cma, optimizer/policy=system): the thesis's actor
    _target_: safelearn.agents.policy.rbf_policy
    _partial_: true
    low: ${..features.low}
    high: ${..features.high}
    samples: 1000               # "1000 samples were randomly collected from the environment" (4.3)
    n_features: 400
    gammas: [5.0, 2.0, 1.0, 0.5]
    min_std: 1.0e-5             # Table 4.1: softplus + 1e-5
  trajectory:           # what the trajectory figures plot (thesis figures 4.8, 4.10, 4.12, 4.14)
    index: 0
    label: x1 (position)
    goal: 0.45
    range: [-1.2, 0.6]
