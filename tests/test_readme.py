"""The code blocks of README.md and docs/*.md run as pasted, so the docs cannot rot.

Every fenced block of README.md and of the pages in docs/ is read:

- ``python`` blocks run as pasted, each in a fresh interpreter in an empty folder, and must
  print something;
- each ``starbench`` command of an ``sh`` block either runs here, in a temporary folder with
  the repository's ``.venv/bin`` (exit 0 expected), or is listed in ``SLOW`` with the reason
  it is not run in the test suite (then its options are parsed and a sweep's points
  validated). A command in neither fails the test, so a new command in the docs must be
  looked at. Other lines of an ``sh`` block (``make ...``) are not run; a ``tools/`` script
  they name must exist;
- ``text`` blocks are diagrams and listings; any other language fails the test.

The site itself is built with ``mkdocs build --strict`` (skipped only where mkdocs is not
installed).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
BIN = Path(sys.executable).parent
LANGUAGES = {"python", "sh", "text"}

# Commands (matched by their first words after `starbench`) left out here, and why.
SLOW = {
    "eval run": "a full sweep (tens of seconds to minutes); eval run is tested on small scenes",
    "dataset generate": "1,000 frames; datasets are tested on small ones in test_dataset.py",
    "view": "opens or writes a rerun recording of a dataset made by the command before it",
    "catalog fetch": "downloads the full Tycho-2 from CDS (network)",
    "catalog build-db": "builds a pattern database (about a minute); tested in test_identify.py",
    "catalog info --timing": "times a cold parse of the whole catalogue (seconds); "
                             "catalog info runs as pasted in docs/catalogue.md",
    "eval table2": "the paper's full table (minutes)",
    "eval table3": "minutes with its seeds; tested in test_table3.py",
    "eval fig10": "minutes; tested in test_table3.py",
    "eval identify": "hundreds of frames; tested in test_identify.py",
    "eval rolling": "a sweep; tested in test_rolling.py",
    "eval limit": "minutes (frames x rates x axes x methods); tested in test_limit.py",
    "eval crlb": "a Monte Carlo run",
    "eval compare-renderers": "Mitsuba frames",
    "render --renderer mitsuba": "needs Mitsuba's LLVM variant; the same command runs in "
                                 "test_mitsuba.py::test_render_dispatch_and_cli",
    "render --omega 0 --seed 3": "the read-out chain's static frame; a render of the same "
                                 "scene runs as pasted in README.md",
    "bench": "benchmarks are timed runs, not tests",
    "solve": "needs a frame made by a command before it",
}

_FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```[ \t]*$", flags=re.S | re.M)


def _blocks() -> list[tuple[str, str, str]]:
    """(page, language, body) of every fenced block, in page order."""
    out = []
    for page in PAGES:
        for lang, body in _FENCE.findall(page.read_text(encoding="utf-8")):
            out.append((page.relative_to(ROOT).as_posix(), lang, body))
    return out


BLOCKS = _blocks()


def _sh_lines() -> list[str]:
    out = []
    for _, lang, block in BLOCKS:
        if lang != "sh":
            continue
        joined = block.replace("\\\n", " ")
        for line in joined.splitlines():
            line = line.split("  #")[0].strip()
            out.extend(part.strip() for part in line.split("&&") if part.strip())
    return out


def _commands() -> list[str]:
    """The ``starbench`` commands of the sh blocks, each once (pages repeat some)."""
    cmds = [p for p in _sh_lines() if "starbench" in p.split(" ")[0]]
    return list(dict.fromkeys(" ".join(c.split()) for c in cmds))


def _slow_reason(cmd: str) -> str | None:
    words = shlex.split(cmd)[1:]
    for key, why in SLOW.items():
        if words[: len(key.split())] == key.split():
            return why
    return None


COMMANDS = _commands()
PYTHON_BLOCKS = list(dict.fromkeys(body for _, lang, body in BLOCKS if lang == "python"))


def test_the_docs_have_commands():
    assert len(COMMANDS) >= 5


def test_every_block_has_a_known_language():
    bad = [(page, lang) for page, lang, _ in BLOCKS if lang not in LANGUAGES]
    assert not bad, f"fenced blocks must be one of {sorted(LANGUAGES)}: {bad}"


def test_scripts_named_in_sh_blocks_exist():
    for line in _sh_lines():
        for word in shlex.split(line):
            if word.startswith("tools/"):
                assert (ROOT / word).is_file(), line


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


def test_the_readme_has_a_python_example():
    assert any(lang == "python" for page, lang, _ in BLOCKS if page == "README.md"), \
        "README.md holds no ```python block"


@pytest.mark.parametrize("code", PYTHON_BLOCKS, ids=[f"python-{i}" for i in
                                                     range(len(PYTHON_BLOCKS))])
def test_readme_python_block_runs_as_pasted(code, tmp_path):
    """Each Python block runs in a fresh interpreter, in an empty folder, and prints."""
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip()


def test_the_site_builds_strictly(tmp_path):
    """`make docs`: mkdocs.yml and docs/ build with no warning (API pages included)."""
    exe = BIN / "mkdocs"
    if not exe.exists():
        pytest.skip("mkdocs is not installed (the docs extra)")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    res = subprocess.run([str(exe), "build", "--strict", "--quiet", "--site-dir",
                          str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, check=False, env=env)
    assert res.returncode == 0, res.stderr[-4000:]
    assert (tmp_path / "site" / "api" / "processing" / "index.html").is_file()
