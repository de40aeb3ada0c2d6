"""The sweep's design: the parameter points of its runs, and each run's world seed.

- ``grid``: the full factorial product of every parameter's grid values (:meth:`Parameter.grid_values`),
  the first parameter varying slowest; run ``i`` is the ``i``-th point of that product.
- ``random``: ``samples`` independent points, uniform over each ``range``, uniform over each ``values``
  list, drawn from ``numpy.random.default_rng(SeedSequence(seed))``.
- ``sobol``: ``samples`` points of a scrambled Sobol sequence (scipy.stats.qmc, seeded by the same
  generator) in the unit cube, mapped to each ``range`` linearly and to each ``values`` list by equal
  intervals (``u`` in ``[k/n, (k+1)/n)`` -> the ``k``-th value).

World seeds: run ``i`` flies with ``world_seed(seed, i)`` in every variant (the variants of one sample see
the same noise, so their ratio compares the methods, not the dice), from ``SeedSequence(seed,
spawn_key=(1, i))``: independent of the points' stream, of the number of runs and of who flies them.
Pure functions of the spec.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from teleopd.study.spec import Parameter, SweepSpec

_POINTS_KEY = 0
_WORLD_KEY = 1


def design_points(spec: SweepSpec) -> list[dict[str, Any]]:
    """The parameter values of every run, in run order (key -> value)."""
    params = spec.parameters
    design = spec.design
    if design.kind == "grid":
        return [
            {p.key: v for p, v in zip(params, combo, strict=True)}
            for combo in itertools.product(*(p.grid_values() for p in params))
        ]
    assert design.samples is not None
    rng = np.random.default_rng(np.random.SeedSequence(design.seed, spawn_key=(_POINTS_KEY,)))
    n = design.samples
    if not params:
        return [{} for _ in range(n)]
    if design.kind == "sobol":
        from scipy.stats import qmc

        unit = np.asarray(qmc.Sobol(d=len(params), scramble=True, rng=rng).random(n), dtype=np.float64)
    else:
        unit = rng.random((n, len(params)))
    return [{p.key: _scale(p, float(unit[i, j])) for j, p in enumerate(params)} for i in range(n)]


def _scale(p: Parameter, u: float) -> Any:
    """``u`` in [0, 1) -> a value of ``p`` (see the module docstring)."""
    if p.values is not None:
        return p.values[min(int(u * len(p.values)), len(p.values) - 1)]
    assert p.low is not None and p.high is not None
    return p.low + (p.high - p.low) * u


def world_seed(design_seed: int, run: int) -> int:
    """The simulated world's seed of run ``run`` (a 32-bit whole number)."""
    state = np.random.SeedSequence(design_seed, spawn_key=(_WORLD_KEY, run)).generate_state(1)
    return int(state[0])
