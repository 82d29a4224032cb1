"""The sweep grammar, a small pure object."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from starbench.eval.sweep._grammar import Sweep, SweepError, grid


def test_inclusive_integer_range():
    s = Sweep.parse("omega=0..10")
    assert s.name == "omega_deg_s" and s.values == tuple(range(11))


def test_step_and_list_and_aliases():
    assert Sweep.parse("omega=0..1:0.25").values == (0.0, 0.25, 0.5, 0.75, 1.0)
    assert Sweep.parse("sigma=70,80,90") == Sweep("sigma_dn", (70, 80, 90))
    assert Sweep.parse("axis=x,z").values == ("x", "z")
    assert Sweep.parse("exposure_s=0.1,0.2").values == (0.1, 0.2)
    assert Sweep.parse("a=0.01,0.1").name == "wiener_balance"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("omega=10..0", "start must be <= end"),
        ("omega=a..b", "must be a..b or a..b:step"),
        ("omega=0..10:0", "step must be > 0"),
        ("speed=1..2", "unknown sweep parameter 'speed'; valid names"),
        ("omega", "sweep must look like"),
        ("omega=", "has no values"),
        ("sigma=70,,90", "empty value"),
        ("sigma=70,eighty", "is not a number"),
    ],
)
def test_bad_sweeps_show_the_grammar(text, match):
    with pytest.raises(SweepError, match=match) as info:
        Sweep.parse(text)
    assert "a..b" in str(info.value) or "valid names" in str(info.value)


def test_grid_is_a_product_and_rejects_duplicates():
    pts = grid([Sweep.parse("omega=0..2"), Sweep.parse("sigma=70,80")])
    assert len(pts) == 6 and pts[0] == {"omega_deg_s": 0, "sigma_dn": 70}
    assert pts[-1] == {"omega_deg_s": 2, "sigma_dn": 80}
    assert grid([]) == [{}]
    with pytest.raises(SweepError, match="swept twice"):
        grid([Sweep.parse("omega=0..1"), Sweep.parse("omega_deg_s=3,4")])


@given(st.integers(-50, 50), st.integers(0, 60), st.integers(1, 7))
def test_range_property(a, n, step):
    b = a + n
    vals = Sweep.parse(f"omega={a}..{b}:{step}").values
    assert vals[0] == a and vals[-1] <= b and b - vals[-1] < step
    assert len(vals) == n // step + 1
    assert all(y - x == step for x, y in zip(vals, vals[1:], strict=False))
