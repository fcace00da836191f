"""ament_python package `salsa_ros`: installs the ROS-free core `salsa_core` and the rclpy layer `salsa_ros`."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "salsa_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["salsa_core", "salsa_core.*", "salsa_ros", "salsa_ros.*"]),
    package_data={"salsa_core": ["weights/*.pt"], "salsa_ros": ["*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", glob("config/*.yaml")),
        ("share/" + PACKAGE + "/launch", glob("launch/*.launch.py")),
        ("share/" + PACKAGE + "/rviz", glob("rviz/*.rviz")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="salsa_ros maintainers",
    maintainer_email="salsa_ros@example.com",
    description="LiDAR loop closure for ROS 2 with SALSA place recognition",
    license="MIT",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "loop_node = salsa_ros.loop_node:main",
            "salsa = salsa_core.cli.main:main",
        ],
    },
)
