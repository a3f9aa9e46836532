from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

package_name = 'manip_observer'


def _requirements():
    # the runtime requirements, written once in requirements.txt (ROS itself comes from rosdep
    # or from requirements-ros.txt; the test tools are in requirements-dev.txt)
    lines = (Path(__file__).resolve().parent / 'requirements.txt').read_text().splitlines()
    return [s.strip() for s in lines if s.strip() and not s.lstrip().startswith('#')]


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', sorted(glob('config/*'))),
    ],
    install_requires=['setuptools'] + _requirements(),
    # --cluster (run_experiment, replay_bag --compare) only; dask is imported only with it
    extras_require={'cluster': ['dask[distributed]>=2024.1']},
    zip_safe=True,
    maintainer='manip_observer maintainers',
    maintainer_email='maintainers@manip-observer.org',
    description='Joint-velocity observer for position-only arms, after the reduced-order '
                'observer for underwater manipulators with potentiometers.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim_arm_node = manip_observer.ros.sim_arm_node:main',
            'observer_node = manip_observer.ros.observer_node:main',
            'controller_node = manip_observer.ros.controller_node:main',
            'record_bag = manip_observer.cli.record_bag:main',
            'replay_bag = manip_observer.cli.replay_bag:main',
            'reindex_bag = manip_observer.cli.reindex_bag:main',
            'play_bag = manip_observer.cli.play_bag:main',
            'run_experiment = manip_observer.cli.run_experiment:main',
            'identify_model = manip_observer.cli.identify_model:main',
            'tune_estimator = manip_observer.cli.tune_estimator:main',
            'configure_arm = manip_observer.cli.configure_arm:main',
            'run_composed = manip_observer.ros.run_composed:main',
        ],
    },
)
