"""Config domains, property-tested: values drawn from inside and outside each field's declared domain
are accepted exactly when they lie inside it, and a real run on any of them either works or is
refused in one line."""

from __future__ import annotations

import dataclasses
import math
import operator
import typing

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from collectors.collection.bicycle import BicycleCollectConfig
from learners.lstsq import LstsqConfig
from learners.sac_config import SACConfig
from lfbl_data import read_log
from lfbl_data.config import ConfigError, Domain, as_override, domain_of, load_config
from tests.helpers import FIXTURES
from tests.test_bad_inputs import invoke


def leaves(cls: type, prefix: str = "") -> dict[str, typing.Any]:
    """Every settable key of a config class → its annotated type."""
    found = {}
    for name, kind in typing.get_type_hints(cls, include_extras=True).items():
        base = typing.get_args(kind)[0] if typing.get_origin(kind) is typing.Annotated else kind
        if dataclasses.is_dataclass(base):
            found.update(leaves(base, f"{prefix}{name}."))
        else:
            found[f"{prefix}{name}"] = kind
    return found


def inside(domain: Domain | None, value) -> bool:
    """The domain's meaning, written out independently of lfbl_data.config."""
    domain = domain or Domain()
    items = list(value) if isinstance(value, list) else [value]
    if isinstance(value, list):
        if (domain.length is not None and len(items) != domain.length) or len(items) < domain.min_length:
            return False
        if (domain.ordered and items != sorted(items)) or (domain.unique and len(set(items)) != len(items)):
            return False
    for item in items:
        if isinstance(item, float) and domain.finite and not math.isfinite(item):
            return False
        # operator's comparisons, not item.__gt__: an int against a float bound gives NotImplemented there
        bounds = [
            (domain.gt, operator.gt),
            (domain.ge, operator.ge),
            (domain.lt, operator.lt),
            (domain.le, operator.le),
        ]
        if any(bound is not None and not holds(item, bound) for bound, holds in bounds):
            return False
        if domain.nonzero and item == 0:
            return False
    return True


def values_for(kind) -> st.SearchStrategy:
    """Values of the field's type (and a few of other types), around its domain's bounds."""
    domain = domain_of(kind) or Domain()
    base = typing.get_args(kind)[0] if typing.get_origin(kind) is typing.Annotated else kind
    edges = [b for b in (domain.gt, domain.ge, domain.lt, domain.le) if b is not None]
    near = [e + d for e in edges for d in (-1, -1e-9, 0, 1e-9, 1)]
    if base is float:
        return st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([*near, 0.0, 1.0]))
    if base is int:
        return st.one_of(st.integers(-(2**40), 2**40), st.sampled_from([int(e) for e in near] or [0]))
    if typing.get_origin(base) is tuple:
        item = typing.get_args(base)[0]
        number = st.floats(-1e7, 1e7) if item is float else st.integers(-(10**7), 10**7)
        return st.lists(number, max_size=6)
    if typing.get_origin(base) is typing.Literal:
        return st.sampled_from([*typing.get_args(base), "bogus"])
    return st.nothing()


def cases(cls: type, skip: tuple[str, ...] = ()) -> st.SearchStrategy:
    annotated = {k: v for k, v in leaves(cls).items() if typing.get_origin(v) is typing.Annotated}
    fields = {k: v for k, v in annotated.items() if k not in skip}
    return st.sampled_from(sorted(fields)).flatmap(lambda k: st.tuples(st.just(k), values_for(fields[k])))


NO_CROSS_FIELD = ("batch",)
"""Keys whose acceptance also depends on other fields (batch × steps), left to the table tests."""


@pytest.mark.parametrize("cls", [BicycleCollectConfig, SACConfig, LstsqConfig])
def test_a_value_is_accepted_exactly_when_it_is_inside_its_domain(cls):
    @settings(max_examples=300, deadline=None)
    @given(cases(cls, NO_CROSS_FIELD))
    def check(case):
        key, value = case
        domain = domain_of(leaves(cls)[key])
        try:
            config = load_config(cls, overrides=[as_override(key, value)])
        except ConfigError as err:
            assert key in str(err) or not inside(domain, value), (key, value, err)
            return
        assert inside(domain, value), (key, value)
        got = config
        for part in key.split("."):
            got = getattr(got, part)
        assert list(got) == value if isinstance(value, list) else got == value

    check()


COST = ("episodes", "steps", "batch", "hold_steps", "task.replan_every")
"""Keys a draw could set to minutes of work; their refusals are in the table tests."""


def _runs_or_refuses_in_one_line(prog: str, argv: list[str], out, key, value) -> bool:
    """Run one drawn setting; True when it ran (exit 0), after checking a refusal's form."""
    code, _, err = invoke(prog, [*argv, "--set", as_override(key, value)])
    assert code in (0, 2), (key, value, err)
    if code == 2:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (key, value, err)
        assert not out.exists()
    return code == 0


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=cases(BicycleCollectConfig, COST))
def test_any_collect_setting_either_runs_or_is_refused_in_one_line(case, tmp_path_factory):
    out = tmp_path_factory.mktemp("draw") / "o.mcap"
    argv = ["bicycle", "--out", str(out), "--quiet", "--episodes", "2", "--set", "steps=5"]
    if _runs_or_refuses_in_one_line("lfbl-collect", argv, out, *case):
        assert read_log(out).steps.height >= 2


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=cases(LstsqConfig))
def test_any_lstsq_setting_either_runs_or_is_refused_in_one_line(case, tmp_path_factory):
    out = tmp_path_factory.mktemp("draw") / "lstsq"
    argv = ["lstsq", "--log", str(FIXTURES / "bicycle_small.mcap"), "--out", str(out)]
    if _runs_or_refuses_in_one_line("lfbl-learn", argv, out, *case):
        assert (out / "correction.json").is_file()
