"""Safe-exploration action selection (thesis 3.4): one interface, `Explorer.propose(x) -> Proposal(u, status)`.

`EXPLORERS` maps a short name to the class, for configs and for the contract tests (the policy's own samples,
`safelearn.agents.policy_explorer.PolicyExplorer`, explore too; they live with the policy).
"""

from safelearn.exploration.base import Explorer, Proposal
from safelearn.exploration.qp_filter import QPFilter, QPResult, solve_qp_filter
from safelearn.exploration.random_action import RandomExplorer
from safelearn.exploration.socp import SOCPWorkspace
from safelearn.exploration.ucb import UCBExplorer

__all__ = [
    "EXPLORERS",
    "Explorer",
    "Proposal",
    "QPFilter",
    "QPResult",
    "RandomExplorer",
    "SOCPWorkspace",
    "UCBExplorer",
    "solve_qp_filter",
]

EXPLORERS: dict[str, type[Explorer]] = {
    "random": RandomExplorer,
    "ucb": UCBExplorer,
    "qp_filter": QPFilter,
}
