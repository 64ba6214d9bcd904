from setuptools import find_packages, setup

package_name = "packitin_estimator"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", ["config/estimator.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="PackItIn maintainers",
    maintainer_email="maintainers@packitin.dev",
    description=(
        "Physics-aware object state estimation: mocap poses when an object is "
        "seen, physics predictions when it is hidden."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "packitin_estimator = packitin_estimator.estimator_node:main",
        ],
    },
)
