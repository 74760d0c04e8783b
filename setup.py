"""ament_python package definition of vdna_pr_ros."""

from glob import glob
from pathlib import Path

from setuptools import Distribution, find_packages, setup

PACKAGE = 'vdna_pr_ros'
#: In bin/vdna-pr, replaced by the installing interpreter's path (the launcher is a shell
#: script, so setuptools' own python-shebang rewrite does not apply to it).
PYTHON_PLACEHOLDER = b"'@PYTHON@'"


# setuptools has no build_scripts of its own here: take the one it uses
class BuildScripts(Distribution().get_command_class('build_scripts')):
    """Copy the launchers, writing the interpreter that installs them into each copy."""

    def copy_scripts(self):
        """Copy as setuptools does, then fill in the interpreter's path."""
        outfiles, updated = super().copy_scripts()
        for out in map(Path, outfiles):
            text = out.read_bytes()
            if PYTHON_PLACEHOLDER in text:
                python = "'" + str(self.executable).replace("'", "'\\''") + "'"
                out.write_bytes(text.replace(PYTHON_PLACEHOLDER, python.encode()))
        return outfiles, updated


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
    # The tools and the node start through one shell launcher (bin/vdna-pr; bin/vdna-pr-<tool>
    # and bin/vpr_node link to it and install as copies of it), not console_scripts: an
    # entry-point wrapper started outside its environment dies in a 20-line
    # PackageNotFoundError traceback, and a Ctrl-C while it looks up its entry point prints a
    # KeyboardInterrupt traceback (the launcher ignores signals until its first line of
    # Python). All install into lib/vdna_pr_ros (setup.cfg), where ros2 run looks.
    scripts=sorted(glob('bin/vdna-pr*')) + ['bin/vpr_node'],
    cmdclass={'build_scripts': BuildScripts},
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='vdna_pr_ros developers',
    maintainer_email='vdna-pr-ros@example.invalid',
    description='VDNA-PR sequential visual place recognition for ROS 2 Jazzy.',
    license='Apache-2.0',
)
