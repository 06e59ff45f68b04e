import json
import subprocess
import sys

import numpy as np
import pytest

from palpation.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_analyze_json_matches_table_iii(capsys):
    code, out, err = run(capsys, "analyze", "--theta-l", "30", "--delta", "45", "--length-mm", "55", "--json")
    assert code == 0 and err == ""
    d = json.loads(out)
    np.testing.assert_allclose(d["singular_values"], [26.6912, 26.2796], atol=5e-5)
    assert np.array(d["jacobian"]).shape == (6, 2)
    assert np.array(d["U"]).shape == (6, 6) and np.array(d["V"]).shape == (2, 2)


def test_analyze_plot_writes_png(tmp_path, capsys):
    out = tmp_path / "fig6.png"
    code, text, _ = run(capsys, "analyze", "--theta-l", "90", "--delta", "45", "--plot", str(out))
    assert code == 0 and "sensible directions: 1" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("argv, needle", [
    (["analyze", "--theta-l", "30"], "--delta"),
    (["analyze", "--theta-l", "abc", "--delta", "0"], "--theta-l"),
    (["analyze", "--theta-l", "30", "--delta", "0", "--length-mm", "-5"], "--length-mm"),
    (["analyze", "--theta-l", "30", "--delta", "0", "--normal", "0,0,0"], "normal is the zero vector"),
    (["nosuch"], "invalid choice"),
])
def test_bad_usage_is_one_line_exit_2(capsys, argv, needle):
    code, out, err = run(capsys, *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("palpation: error: ") and needle in lines[0]


def test_console_script_version():
    r = subprocess.run([sys.executable, "-m", "palpation", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("palpation ")


def test_readme_quick_start_and_config_reference_are_current():
    from pathlib import Path

    from palpation.config import default_toml
    root = Path(__file__).resolve().parent.parent
    readme = (root / "README.md").read_text()
    block = readme.split("## Quick start", 1)[1].split("```", 2)[1].strip().splitlines()
    assert len(block) == 2 and block[0].endswith("palpation scan") and "pytest" in block[1]
    assert block[1] in (root / ".ci" / "run").read_text()       # CI runs the README's test command
    assert default_toml().strip() in (root / "docs" / "config.md").read_text()   # the config reference


def test_a_negative_normal_can_follow_its_option_with_a_space():
    from tests.helpers import cli
    spaced = cli("analyze", "--theta-l", "30", "--delta", "45", "--normal", "-1,0,0", "--json")
    joined = cli("analyze", "--theta-l", "30", "--delta", "45", "--normal=-1,0,0", "--json")
    assert spaced.returncode == 0, spaced.stderr
    assert spaced.stdout == joined.stdout
    other = cli("analyze", "--theta-l", "30", "--delta", "45", "--normal", "-0.6,0.8,0", "--json")
    assert other.returncode == 0 and other.stdout != spaced.stdout
    three = cli("analyze", "--theta-l", "30", "--delta", "45", "--normal", "-1", "0", "0", "--json")
    assert three.returncode == 0, three.stderr
    assert three.stdout == spaced.stdout
    assert json.loads(spaced.stdout)["normal_fraction"] is not None
    # two numbers are not a vector: one line naming what was given
    from tests.helpers import one_line_error
    line = one_line_error(cli("analyze", "--theta-l", "30", "--delta", "45", "--normal", "-1", "0"))
    assert "--normal" in line and "three numbers" in line
