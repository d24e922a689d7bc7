# Beyond the thesis: explore with samples of the current policy (pi_exp = pi_theta), verified by the loop as in
# Algorithm 3, so the GP learns where the policy goes. Needs optimizer=actor_critic.
_target_: experiments.app.factories.policy_explorer
_partial_: true
