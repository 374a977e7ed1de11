from glob import glob

from setuptools import find_packages, setup

PACKAGE = "rbf_controller"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*", "sim_plant", "sim_plant.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        (f"share/{PACKAGE}/urdf", sorted(glob("urdf/*.urdf"))),
    ],
    install_requires=["setuptools", "numpy", "numba", "PyYAML", "mcap", "matplotlib",
                      "Markdown", "pin", "mujoco", "optuna", "optuna-dashboard",
                      "psycopg2-binary"],
    zip_safe=True,
    maintainer="rbf_controller maintainers",
    maintainer_email="rbf_controller@example.com",
    description="Feedback linearization + online RBF estimator for robot joint tracking, with a kernel study",
    license="Apache-2.0",
    python_requires=">=3.12",
    entry_points={
        "console_scripts": [
            f"experiment = {PACKAGE}.study.experiment:main",
            f"controller = {PACKAGE}.nodes.controller:main",
            f"plant = sim_plant.plant_node:main",
            f"qarm_driver = {PACKAGE}.nodes.qarm_driver:main",
            f"reference = {PACKAGE}.nodes.reference:main",
            f"recorder = {PACKAGE}.nodes.recorder:main",
            f"metrics = {PACKAGE}.scoring.metrics_cli:main",
            f"tune = {PACKAGE}.tuning.cli:main",
        ],
    },
)
