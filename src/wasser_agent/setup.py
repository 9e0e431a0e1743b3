"""Install wasser_agent as an ament_python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'wasser_agent'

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
            'agent = wasser_agent.agent_node:main',
            'agent_team = wasser_agent.team_node:main',
            'belief_check = wasser_agent.belief_check_node:main',
            'belief_relay = wasser_agent.belief_relay_node:main',
        ],
    },
)
