"""ament_python package definition of vdna_pr_ros."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'vdna_pr_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
        # the shipped encoder E (vdna_pr_ros/encoder/shipped.py finds it here)
        ('share/' + PACKAGE + '/encoders', glob('encoders/*.pt') + glob('encoders/*.md')),
    ],
    # The tools start through one shell launcher (bin/vdna-pr; bin/vdna-pr-<tool> link to it and
    # install as copies of it), not console_scripts: an entry-point wrapper started outside
    # its environment dies in a 20-line PackageNotFoundError traceback, the launcher says in one
    # line what to source. Both install into lib/vdna_pr_ros (setup.cfg).
    scripts=sorted(glob('bin/vdna-pr*')),
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='vdna_pr_ros developers',
    maintainer_email='vdna-pr-ros@example.invalid',
    description='VDNA-PR sequential visual place recognition for ROS 2 Jazzy.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'vpr_node = vdna_pr_ros.launch:vpr_node',
        ],
    },
)
