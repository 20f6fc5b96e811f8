"""Constants and a helper shared by the learning modules (config checks are in
``systems.validation``)."""

import math

_EPS = 1e-7
_LOG_2PI = math.log(2.0 * math.pi)


def _logit(p: float) -> float:
    return math.log(p) - math.log1p(-p)
