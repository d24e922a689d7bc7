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
