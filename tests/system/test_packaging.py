"""The wheel carries what it needs: built, installed into a fresh venv outside the checkout,
and run from a temporary folder, as a user who installs the package would."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

from tests.helpers import REPO


def _build_wheel(out: Path) -> Path:
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(REPO)]
    if importlib.util.find_spec("setuptools") is not None:
        cmd.insert(4, "--no-build-isolation")  # the locked build backend, no download
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=out)
    assert done.returncode == 0, done.stderr[-2000:]
    (wheel,) = out.glob("tval-*.whl")
    return wheel


def _fresh_venv(path: Path) -> Path:
    """A venv that sees this interpreter's packages (the dependencies) through a .pth
    line: a path added so is not a site folder, so no editable install's hook in it runs."""
    venv.EnvBuilder(with_pip=False).create(path)
    python = path / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    paths = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (Path(site) / "deps.pth").write_text("".join(p + "\n" for p in paths))
    return python


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("wheel")
    wheel = _build_wheel(root)
    with zipfile.ZipFile(wheel) as zf:
        assert zf.read("tval_ecu/data/tval.dbc") == (REPO / "dbc" / "tval.dbc").read_bytes()
    python = _fresh_venv(root / "venv")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", wheel],
        check=True,
        capture_output=True,
        timeout=600,
    )
    return python


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("TVAL_DBC", "PYTHONPATH")}
    return env


def test_wheel_installs_and_runs_outside_the_checkout(installed: Path, tmp_path: Path) -> None:
    bindir = installed.parent
    where = subprocess.run(
        [str(installed), "-c", "import tval_ecu, sim_bench; print(tval_ecu.__file__)"],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert Path(where.strip()).is_relative_to(installed.parents[1])
    for tool in ("tval-bench", "tval-ecu"):
        done = subprocess.run(
            [str(bindir / tool), "--version"], cwd=tmp_path, env=_env(), capture_output=True
        )
        assert done.returncode == 0
        assert done.stdout.decode().strip() == "tval 0.1.0"  # no checkout: no commit
    params = subprocess.run(
        [str(bindir / "tval-ecu"), "params"], cwd=tmp_path, env=_env(), capture_output=True
    )
    assert params.returncode == 0, params.stderr.decode()[-2000:]
    args = ["--scenario", "short-mixed", "--duration", "3", "--particles", "500", "--no-plots"]
    run = subprocess.run(
        [bindir / "tval-bench", "run", *args, "--quiet", "--out", "out"],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        timeout=1800,
    )
    assert run.returncode == 0, run.stderr.decode()[-2000:]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["tval_version"] == {"package": "0.1.0", "git_commit": None, "git_modified": None}
    side = json.loads((tmp_path / "out" / "bus.log.ecu.json").read_text())
    assert side["tval_version"]["package"] == "0.1.0"
    assert (tmp_path / "out" / "bus.log").stat().st_size > 0
