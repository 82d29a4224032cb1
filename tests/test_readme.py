"""The README's shell commands run as pasted (the quick ones), so the docs cannot rot.

Every ``sh`` block of README.md is read; each ``starbench`` command in it either runs here, in a
temporary folder with the repository's ``.venv/bin`` (exit 0 expected), or is listed in
``SLOW`` with the reason it is not run in the test suite. A command in neither fails the test,
so a new README command must be looked at.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
BIN = Path(sys.executable).parent

# Commands (matched by their first words after `starbench`) left out here, and why.
SLOW = {
    "eval run": "a full sweep (tens of seconds to minutes); eval run is tested on small scenes",
    "dataset generate": "1,000 frames; datasets are tested on small ones in test_dataset.py",
    "view": "opens or writes a rerun recording of a dataset made by the command before it",
    "catalog fetch": "downloads the full Tycho-2 from CDS (network)",
    "catalog build-db": "builds a pattern database (about a minute); tested in test_identify.py",
    "eval table2": "the paper's full table (minutes)",
    "eval table3": "minutes with its seeds; tested in test_table3.py",
    "eval fig10": "minutes; tested in test_table3.py",
    "eval identify": "hundreds of frames; tested in test_identify.py",
    "eval rolling": "a sweep; tested in test_rolling.py",
    "eval crlb": "a Monte Carlo run",
    "eval compare-renderers": "Mitsuba frames",
    "render --renderer mitsuba": "needs Mitsuba's LLVM variant; the same command runs in "
                                 "test_mitsuba.py::test_render_dispatch_and_cli",
    "bench": "benchmarks are timed runs, not tests",
    "solve": "needs a frame made by a command before it",
}


def _commands() -> list[str]:
    text = README.read_text(encoding="utf-8")
    out = []
    for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S):
        joined = block.replace("\\\n", " ")
        for line in joined.splitlines():
            line = line.split("  #")[0].strip()
            for part in line.split("&&"):
                part = part.strip()
                if "starbench" in part.split(" ")[0]:
                    out.append(part)
    return out


def _slow_reason(cmd: str) -> str | None:
    words = shlex.split(cmd)[1:]
    for key, why in SLOW.items():
        if words[: len(key.split())] == key.split():
            return why
    return None


COMMANDS = _commands()


def test_the_readme_has_commands():
    assert len(COMMANDS) >= 5


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if _slow_reason(c) is None])
def test_quick_readme_command_runs_as_pasted(cmd, tmp_path):
    exe = BIN / "starbench"
    if not exe.exists():
        pytest.skip("no starbench console script beside this interpreter")
    words = shlex.split(cmd)
    argv = [str(exe), *words[1:]]
    res = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                         check=False)
    assert res.returncode == 0, (cmd, res.stderr[-2000:])
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if _slow_reason(c) is not None])
def test_slow_readme_command_parses_and_validates(cmd):
    """The long commands are not run, but their options must parse, and a sweep's points must
    be valid for its scene (what `eval run` checks before it creates anything)."""
    from starbench.eval.cli import build_parser

    args = build_parser().parse_args(shlex.split(cmd)[1:])
    if getattr(args, "eval_cmd", None) == "run":
        from starbench.eval.sweep._runner import RunConfig, validate_points

        cfg = RunConfig(scene=args.scene, sweeps=tuple(args.sweep or ["omega=0..10"]),
                        axis=args.axis, runs=args.runs, seed=args.seed)
        validate_points(cfg, cfg.points())


PYTHON_BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)


def test_the_readme_has_a_python_example():
    assert PYTHON_BLOCKS, "README.md holds no ```python block"


@pytest.mark.parametrize("code", PYTHON_BLOCKS, ids=[f"python-{i}" for i in
                                                     range(len(PYTHON_BLOCKS))])
def test_readme_python_block_runs_as_pasted(code, tmp_path):
    """Each Python block runs in a fresh interpreter, in an empty folder, and prints."""
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip()
