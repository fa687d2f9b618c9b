"""The project's promises about itself: README commands, CI script, command-line entry point."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    setup = text.split("## Set up on a fresh machine", 1)[1].split("\n## ", 1)[0]
    return [c.strip() for c in re.findall(r"```bash\n(.*?)```", setup, re.S)]


def test_readme_has_exactly_two_setup_commands_demo_and_tests():
    commands = _readme_commands()
    assert len(commands) == 2, commands
    assert commands[0].endswith("fluorokin demo")
    assert "pytest" in commands[1]


def test_ci_runs_exactly_the_readme_test_command():
    test_command = _readme_commands()[1]
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_command in [line.strip() for line in ci]


def test_assets_cache_is_ignored_by_git():
    ignore = (ROOT / ".gitignore").read_text()
    assert "assets/cache/*" in ignore


def test_cli_help_lists_the_commands():
    out = subprocess.run([sys.executable, "-m", "viewer.cli", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for command in ("demo", "synth", "info", "overlay", "bench"):
        assert command in out.stdout


def test_recon_imports_no_ui_and_no_file_formats():
    """recon/ is the engine: no viser, no SQLite, no sessions."""
    for path in (ROOT / "recon").rglob("*.py"):
        source = path.read_text()
        for forbidden in ("import viser", "import sqlite3", "from sessions", "import sessions", "from viewer"):
            assert forbidden not in source, f"{path.name} has {forbidden!r}"
