from setuptools import find_packages, setup

PACKAGE = "cosfly_policy"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    # Shipped checkpoints (policies.default_checkpoint) travel with the package.
    package_data={PACKAGE: ["checkpoints/*/*.json", "checkpoints/*/*.safetensors"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="CosFly maintainers",
    maintainer_email="maintainers@cosfly.dev",
    description="CosFly-VLA model, baselines, feasibility clamp, receding-horizon controller, training recipe and the tracker node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "tracker = cosfly_policy.tracker_node:main",
            "cosfly-train = cosfly_policy.training.cli:main",
            "cosfly-closedloop = cosfly_policy.closedloop_cli:main",
        ],
    },
)
