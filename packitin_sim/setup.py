from setuptools import find_packages, setup

package_name = "packitin_sim"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", ["config/hardware.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="PackItIn maintainers",
    maintainer_email="maintainers@packitin.dev",
    description=(
        "MuJoCo emulator of the Franka Panda, its vacuum pump and the OptiTrack "
        "mocap system, and the scene generator."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "packitin_hardware = packitin_sim.hardware_node:main",
        ],
    },
)
