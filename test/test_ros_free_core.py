"""salsa_core must import and run without any ROS package."""

import subprocess
import sys
import textwrap

BLOCKER = textwrap.dedent(
    """
    import importlib.abc, sys
    BLOCKED = ("rclpy", "sensor_msgs", "nav_msgs", "geometry_msgs", "std_msgs", "std_srvs",
               "visualization_msgs", "diagnostic_msgs", "tf2_ros", "tf2_msgs", "builtin_interfaces")
    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"ROS package {name} imported by salsa_core")
    sys.meta_path.insert(0, Block())
    import pkgutil, importlib, salsa_core
    for mod in pkgutil.walk_packages(salsa_core.__path__, "salsa_core."):
        importlib.import_module(mod.name)
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    assert not loaded, loaded
    print("ok", len([m for m in sys.modules if m.startswith("salsa_core")]))
    """
)


def test_salsa_core_imports_without_ros():
    proc = subprocess.run([sys.executable, "-c", BLOCKER], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("ok")
    assert int(proc.stdout.split()[1]) > 5


def test_blocker_really_blocks_rclpy():
    code = BLOCKER.split("import pkgutil")[0] + "import rclpy\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "ROS package rclpy" in proc.stderr
