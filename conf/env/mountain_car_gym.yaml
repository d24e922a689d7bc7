# Mountain Car with Gym's semi-implicit update, exactly MountainCarContinuous-v0: the physics of Experiments 2-3.
# Under explicit Euler (mountain_car.yaml), which injects energy, constant full throttle climbs the hill from
# every start, so the policy-optimisation task would be trivial (README, reproduction notes).
defaults:
  - mountain_car
  - _self_
integrator: semi_implicit
