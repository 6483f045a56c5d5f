"""Packaging for sandwich_estimator: plain ``pip install`` and ``colcon build`` (ament_python)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'sandwich_estimator'


def _share_globs(patterns: dict[str, str]) -> list[tuple[str, list[str]]]:
    """data_files entries share/<pkg>/<dir> for the files a glob matches; none if it matches none."""
    entries = []
    for subdir, pattern in patterns.items():
        files = sorted(glob(pattern))
        if files:
            entries.append(('share/' + package_name + '/' + subdir, files))
    return entries


ros_requires = ['ros-jazzy-rclpy[fastrtps]', 'ros-jazzy-common-interfaces']

setup(
    name=package_name,
    version='0.1.0',
    description='State estimation for backlash "sandwich" systems (modified Kalman filters)',
    license='Apache-2.0',
    maintainer='sandwich_estimator maintainers',
    maintainer_email='sandwich_estimator@example.com',
    python_requires='>=3.10',
    packages=find_packages(exclude=['test', 'test.*']),
    # Built-in models inside the package, so importlib.resources finds them after pip install.
    package_data={package_name: ['models/*.yaml', 'py.typed']},
    # The ament layout that colcon / `ros2 run` / ament_index_python expect.
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        *_share_globs({'models': package_name + '/models/*.yaml', 'config': 'config/*.yaml'}),
    ],
    install_requires=['numpy', 'PyYAML', 'rosbags', 'mcap'],
    extras_require={
        'ros': ros_requires,
        'plot': ['matplotlib'],
        'test': [
            'pytest',
            'hypothesis',
            'colcon-common-extensions',
            'matplotlib',
            'ruff',
            'mypy',
            'numba>=0.60',
            *ros_requires,
        ],
        'fast': ['numba>=0.60'],
        'bench': ['filterpy', 'numba>=0.60'],
    },
    entry_points={
        'console_scripts': [
            'sandwich = sandwich_estimator.cli:main',
            'simulator_node = sandwich_estimator.ros.simulator_node:main',
            'estimator_node = sandwich_estimator.ros.estimator_node:main',
            'replay_node = sandwich_estimator.ros.replay_node:main',
            'recorder_node = sandwich_estimator.ros.recorder_node:main',
        ],
    },
)
