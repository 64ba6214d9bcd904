from setuptools import find_packages, setup

package_name = "packitin_franka_bridge"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", ["config/franka_bridge.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="PackItIn maintainers",
    maintainer_email="maintainers@packitin.dev",
    description="Bridge from the PackItIn graph to a real Franka Panda under franka_ros2.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "packitin_franka_bridge = packitin_franka_bridge.bridge_node:main",
        ],
    },
)
