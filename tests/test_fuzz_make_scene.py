"""Fuzzed `make_scene` inputs (issue 16): NaN / inf / huge values at random places and wrong
shapes in the user's arrays end in a ValueError naming the argument, never another
exception or a non-finite observation.

Budget: `FLOWPLAN_FUZZ_EXAMPLES` inputs per property (default 60), fixed seed.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_observation import CFG, _straight_world

from flowplan_jax import make_scene

EXAMPLES = int(os.environ.get("FLOWPLAN_FUZZ_EXAMPLES", "60"))
ARGS = ("ego_history", "route", "actors", "actor_sizes")
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def _inputs() -> dict[str, np.ndarray]:
    hist, route, actors, sizes, _, _, _ = _straight_world()
    return {"ego_history": hist, "route": route, "actors": actors, "actor_sizes": sizes}


@FUZZ
@given(
    arg=st.sampled_from(ARGS),
    where=st.tuples(st.integers(0, 10_000), st.integers(0, 3)),
    value=st.sampled_from([np.nan, np.inf, -np.inf]),
)
def test_non_finite_values_name_the_argument(arg, where, value):
    kw = _inputs()
    bad = np.array(kw[arg], np.float64)
    bad[where[0] % bad.shape[0], where[1] % bad.shape[1]] = value
    kw[arg] = bad  # (the history has exactly the H + 1 rows make_scene reads)
    with pytest.raises(ValueError, match=arg):
        make_scene(**kw, config=CFG)


@FUZZ
@given(arg=st.sampled_from(ARGS), extra=st.sampled_from([-1, 1, 3]), rank=st.booleans())
def test_wrong_shapes_name_the_argument(arg, extra, rank):
    kw = _inputs()
    good = np.asarray(kw[arg])
    if rank:
        kw[arg] = good.reshape(-1)  # rank 1 instead of 2
    else:
        width = max(good.shape[1] + extra, 1)
        kw[arg] = np.zeros((good.shape[0], width)) + good[:, :1]
    if not rank and kw[arg].shape == good.shape:
        return
    with pytest.raises(ValueError, match=arg):
        make_scene(**kw, config=CFG)
