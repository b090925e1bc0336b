from setuptools import find_packages, setup

PACKAGE = "cosfly_sim"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    package_data={PACKAGE: ["suites/*.json"]},  # the shipped episode suites
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="CosFly maintainers",
    maintainer_email="maintainers@cosfly.dev",
    description="PyBullet city simulator, pedestrians, UAV, camera, line-of-sight visibility, expert planner, episode suites, the sim bridge and the MAVLink bridge.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "bridge = cosfly_sim.bridge_node:main",
            "expert = cosfly_sim.expert_node:main",
            "mavlink_bridge = cosfly_sim.mavlink_bridge_node:main",
            "cosfly-suite = cosfly_sim.suite_cli:main",
        ],
    },
)
