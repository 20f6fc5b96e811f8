"""The deployable study's switching rules, one module each, behind one protocol and a registry
(``registry``): the experts' and learners' reference arms, DropoutDAgger's fixed threshold,
ThriftyDAgger's quantile, split conformal, the paper's per-scenario CEM, CEM over the mixture
and its certified choice."""

from diagrams.algorithms.rules.registry import (
    LOOPS,
    SWITCH_LOOP,
    Calibration,
    RuleInputs,
    SwitchingRule,
    arm_names,
    register,
    rule,
    rules,
    unregister,
)

__all__ = [
    "LOOPS",
    "SWITCH_LOOP",
    "Calibration",
    "RuleInputs",
    "SwitchingRule",
    "arm_names",
    "register",
    "rule",
    "rules",
    "unregister",
]
