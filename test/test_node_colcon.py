"""The ament_python layout: `colcon build` installs loop_node where `ros2 run` looks for it, with
package.xml, the ament index marker, the config files, the launch file and the RViz view; the installed executable starts and
exits cleanly."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from salsa_ros.probe import ros_environment

ROOT = Path(__file__).resolve().parents[1]
DOMAIN_ID = 45  # this module's private ROS domain
COLCON = Path(sys.executable).with_name("colcon")


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory) -> Path:
    if not COLCON.exists() and shutil.which("colcon") is None:
        pytest.skip("colcon is not installed; `pip install -c constraints.txt colcon-common-extensions` into the venv")
    colcon = str(COLCON) if COLCON.exists() else shutil.which("colcon")
    workspace = tmp_path_factory.mktemp("colcon_ws")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    result = subprocess.run(
        [colcon, "--log-base", "log", "build", "--paths", str(ROOT), "--build-base", "build", "--install-base", "install"],
        cwd=workspace, env=env, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return workspace / "install" / "salsa_ros"


def _installed_env(prefix: Path) -> dict[str, str]:
    """What sourcing the workspace's setup script sets for a Python package (and ros2 run needs)."""
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    env = ros_environment(DOMAIN_ID)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(filter(None, [str(prefix), env.get("AMENT_PREFIX_PATH")]))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site), env.get("PYTHONPATH")]))
    return env


def test_layout_is_what_ros2_run_expects(colcon_install: Path):
    assert (colcon_install / "share" / "ament_index" / "resource_index" / "packages" / "salsa_ros").is_file()
    assert (colcon_install / "share" / "salsa_ros" / "package.xml").is_file()
    assert (colcon_install / "share" / "salsa_ros" / "config" / "loop_node.yaml").is_file()
    assert (colcon_install / "share" / "salsa_ros" / "launch" / "loop_node.launch.py").is_file()  # where `ros2 launch salsa_ros` looks
    assert (colcon_install / "share" / "salsa_ros" / "rviz" / "loop_node.rviz").is_file()
    env = _installed_env(colcon_install)
    lookup = subprocess.run(
        [sys.executable, "-c",
         "from ament_index_python.packages import get_package_prefix; import salsa_ros; "
         "print(get_package_prefix('salsa_ros')); print(salsa_ros.__file__)"],
        env=env, cwd=colcon_install, capture_output=True, text=True, timeout=60,
    )
    assert lookup.returncode == 0, lookup.stderr
    prefix, module = lookup.stdout.split()
    assert Path(prefix) == colcon_install
    assert Path(module).is_relative_to(colcon_install), "the installed salsa_ros must shadow the source tree"
    assert os.access(colcon_install / "lib" / "salsa_ros" / "loop_node", os.X_OK)


def test_installed_loop_node_runs_with_the_installed_params_file(colcon_install: Path, tmp_path: Path):
    executable = colcon_install / "lib" / "salsa_ros" / "loop_node"  # where `ros2 run salsa_ros loop_node` resolves
    params = colcon_install / "share" / "salsa_ros" / "config" / "loop_node.yaml"
    env = _installed_env(colcon_install)

    refused = subprocess.run(
        [str(executable), "--ros-args", "--params-file", str(params), "-p", "odometry.voxel_size_m:=-1.0"],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert "odometry.voxel_size_m" in refused.stdout + refused.stderr

    log_path = tmp_path / "node.log"
    with log_path.open("w") as log:
        process = subprocess.Popen([str(executable), "--ros-args", "--params-file", str(params)], env=env, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while "listening on" not in log_path.read_text():
            assert process.poll() is None and time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 0, log_path.read_text()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert "shut down cleanly" in log_path.read_text()
