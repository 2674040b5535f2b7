"""ament_python package pv_thermal_matcher (colcon on a ROS 2 Jazzy install, or pip -e here)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'pv_thermal_matcher'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=[PACKAGE, f'{PACKAGE}.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='pv_thermal_matcher maintainers',
    maintainer_email='maintainers@pv-thermal-matcher.invalid',
    description='Point-and-line sparse matching and incremental aerial triangulation of UAV '
                'thermal images of PV power stations.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            f'simulate_flight = {PACKAGE}.cli.simulate_flight:main',
            f'evaluate = {PACKAGE}.cli.evaluate:main',
            f'process_bag = {PACKAGE}.cli.process_bag:main',
            f'matcher_node = {PACKAGE}.cli.matcher_node:main',
            f'replay_bag = {PACKAGE}.cli.replay_bag:main',
        ],
    },
)
