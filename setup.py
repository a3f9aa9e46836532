from glob import glob

from setuptools import find_packages, setup

package_name = 'manip_observer'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', sorted(glob('config/*'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='manip_observer maintainers',
    maintainer_email='maintainers@manip-observer.org',
    description='Joint-velocity observer for position-only arms, after the reduced-order '
                'observer for underwater manipulators with potentiometers.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'sim_arm_node = manip_observer.sim_arm_node:main',
            'observer_node = manip_observer.observer_node:main',
            'controller_node = manip_observer.controller_node:main',
            'record_bag = manip_observer.record_bag:main',
            'replay_bag = manip_observer.replay_bag:main',
            'reindex_bag = manip_observer.reindex_bag:main',
            'play_bag = manip_observer.play_bag:main',
            'run_experiment = manip_observer.experiment:main',
            'identify_model = manip_observer.identify_model:main',
            'run_composed = manip_observer.run_composed:main',
        ],
    },
)
