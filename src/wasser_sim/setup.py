"""Install wasser_sim as an ament_python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'wasser_sim'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='Wasser engineering',
    maintainer_email='engineering@wasser-robotics.org',
    description='See package.xml.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'simulator = wasser_sim.sim_node:main',
            'bridge = wasser_sim.bridge_node:main',
        ],
    },
)
