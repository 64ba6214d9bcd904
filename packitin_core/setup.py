from setuptools import find_packages, setup

package_name = "packitin_core"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", ["config/catalogue.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="PackItIn maintainers",
    maintainer_email="maintainers@packitin.dev",
    description=(
        "The world model every PackItIn node shares: the Panda and its tool, the object "
        "catalogue, scenes, MuJoCo world building, trajectory tracking, pose and footprint "
        "checks, scene messages and rclpy helpers."
    ),
    license="Apache-2.0",
)
