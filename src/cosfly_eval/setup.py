from setuptools import find_packages, setup

PACKAGE = "cosfly_eval"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="CosFly maintainers",
    maintainer_email="maintainers@cosfly.dev",
    description="Crash-safe rosbag2 recorder, bag-based open- and closed-loop metrics, benchmark reports, tables and plots.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "recorder = cosfly_eval.recorder_node:main",
            "evaluator = cosfly_eval.evaluator_node:main",
            "cosfly-eval = cosfly_eval.cli:main",
            "cosfly-bag = cosfly_eval.bag_cli:main",
            "cosfly-compare = cosfly_eval.compare:main",
            "cosfly-openloop = cosfly_eval.openloop_cli:main",
        ],
    },
)
