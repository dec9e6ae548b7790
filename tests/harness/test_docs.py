"""The documentation holds together: every relative link in README.md, CHANGELOG.md and docs/
resolves (file and #anchor), the README stays a front door, and every command it shows exists
(`--help` exits 0, run in-process: console scripts through their entry point, `python -m` (the
benchmark scripts too) and `python <file>.py` through runpy)."""
import re
import runpy
import sys
import tomllib
from importlib import import_module
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOCS = [REPO / "README.md", REPO / "CHANGELOG.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def _prose(text: str) -> str:
    """The text without fenced code blocks and inline code (links there are not links)."""
    return re.sub(r"`[^`\n]*`", "", FENCE.sub("", text))


def github_anchor(heading: str) -> str:
    """The id GitHub gives a Markdown heading: lower case, punctuation but '-' and '_' dropped,
    spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set:
    text = FENCE.sub("", path.read_text())
    return {github_anchor(m.group(1)) for m in re.finditer(r"^#+ (.+)$", text, re.M)}


def test_github_anchor_matches_hand_worked_ids():
    assert github_anchor("Speed (2-core CPU)") == "speed-2-core-cpu"
    assert github_anchor("ICP refinement: distances chosen on val") == "icp-refinement-distances-chosen-on-val"
    assert github_anchor("Looking at a registration (`rgm-register --show`)") == \
        "looking-at-a-registration-rgm-register---show"


def relative_links(path: Path):
    for target in LINK.findall(_prose(path.read_text())):
        if not re.match(r"[a-z]+:", target):   # http:, https:, mailto: are not checked here
            yield target


def test_relative_links_resolve():
    assert (REPO / "docs").is_dir() and len(DOCS) > 3
    broken = []
    for doc in DOCS:
        for target in relative_links(doc):
            file, _, anchor = target.partition("#")
            dest = (doc.parent / file).resolve() if file else doc
            if not dest.exists():
                broken.append(f"{doc.relative_to(REPO)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                broken.append(f"{doc.relative_to(REPO)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


def test_link_checker_sees_a_broken_link(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("[a](missing.md) `[b](in-code.md)` [c](https://example.org)\n```\n[d](fenced.md)\n```\n")
    assert list(relative_links(doc)) == ["missing.md"]


def test_readme_is_a_front_door():
    assert len((REPO / "README.md").read_text().splitlines()) <= 200


def readme_commands():
    """(program, args) of every command the README shows: the lines of its bash blocks and the
    first cell of its commands table."""
    text = (REPO / "README.md").read_text()
    lines = []
    for block in re.findall(r"^```bash\n(.*?)^```", text, re.S | re.M):
        lines += [line.split("#")[0].strip() for line in block.splitlines()]
    lines += re.findall(r"^\| `([^`]+)` \|", text, re.M)
    out = []
    for line in filter(None, lines):
        words = line.split()
        if words[0] == "python":
            out.append((" ".join(words[:3] if words[1] == "-m" else words[:2]), words))
        else:
            out.append((words[0], words))
    return out


def test_readme_shows_the_quick_start_and_each_command():
    programs = {p for p, _ in readme_commands()}
    assert {"./run_default.sh", "./run_tests.sh", "rgm-train", "rgm-benchmark", "rgm-register",
            "rgm-synthmatch", "python -m rgm_scene.synthmatch"} <= programs


def _help_exit_code(program: str, monkeypatch, capsys) -> int:
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    monkeypatch.setattr(sys, "path", list(sys.path))   # a script's sys.path edit stays inside the test
    try:
        if program in scripts:
            module, func = scripts[program].split(":")
            monkeypatch.setattr(sys, "argv", [program, "--help"])
            getattr(import_module(module), func)(["--help"])
        elif program.startswith("python -m "):
            module = program.split()[2]
            monkeypatch.setattr(sys, "argv", [module, "--help"])
            runpy.run_module(module, run_name="__main__", alter_sys=True)
        elif program.startswith("python "):
            script = REPO / program.split()[1]
            monkeypatch.setattr(sys, "argv", [str(script), "--help"])
            runpy.run_path(str(script), run_name="__main__")
        else:
            raise AssertionError(f"the README shows {program!r}, which this test does not know how to check")
    except SystemExit as stop:
        out = capsys.readouterr().out
        assert stop.code != 0 or "usage" in out.lower(), program
        return stop.code or 0
    return 0


@pytest.mark.parametrize("program", sorted({p for p, _ in readme_commands() if not p.startswith("./")}))
def test_readme_command_help_exits_0(program, monkeypatch, capsys):
    assert _help_exit_code(program, monkeypatch, capsys) == 0


@pytest.mark.parametrize("program", sorted({p for p, _ in readme_commands() if p.startswith("rgm-")}))
def test_rgm_commands_take_version(program, monkeypatch, capsys):
    from rgm_scene import __version__

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    module, func = scripts[program].split(":")
    with pytest.raises(SystemExit) as stop:
        getattr(import_module(module), func)(["--version"])
    assert stop.value.code in (0, None) and capsys.readouterr().out.strip() == f"{program} {__version__}"


def test_quick_start_scripts_exist_and_are_executable():
    # not run: both install into .venv first
    for program in {p for p, _ in readme_commands() if p.startswith("./")}:
        path = REPO / program
        assert path.is_file() and path.stat().st_mode & 0o111, program
