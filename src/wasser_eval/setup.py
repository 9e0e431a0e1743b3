"""Install wasser_eval as an ament_python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'wasser_eval'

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
            'recorder = wasser_eval.recorder_node:main',
            'replay = wasser_eval.replay_node:main',
            'viz = wasser_eval.viz_node:main',
            'foxglove = wasser_eval.foxglove_node:main',
        ],
    },
)
