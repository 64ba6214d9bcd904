from setuptools import find_packages, setup

package_name = "packitin_mpc"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", ["config/weights.yaml", "config/mpc.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="PackItIn maintainers",
    maintainer_email="maintainers@packitin.dev",
    description=(
        "Contact-aware iLQR over MuJoCo in an asynchronous MPC, through the "
        "PRE-PACK, INSERT and FINE-TUNE stages."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "packitin_mpc = packitin_mpc.mpc_node:main",
        ],
    },
)
