from glob import glob

from setuptools import find_packages, setup

package_name = "tsma_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools", "numpy", "scipy", "numba", "mcap", "mcap-ros2-support", "pyyaml",
                      "matplotlib", "tqdm"],
    zip_safe=True,
    maintainer="tsma_ros developers",
    maintainer_email="dev@tsma-ros.invalid",
    description="Track stiffness from in-service bogie accelerations (TSMA)",
    license="Apache-2.0",
    tests_require=["pytest"],
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "tsma = tsma_ros.cli:main",
            "tsma_node = tsma_ros.node:main",
        ],
    },
)
