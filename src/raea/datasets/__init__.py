"""Episode datasets on disk in the LeRobot layout (paper §3.2: the data the policy memory bank is built from)."""

from raea.datasets.lerobot import DatasetError, LeRobotDataset, LeRobotWriter

__all__ = ["DatasetError", "LeRobotDataset", "LeRobotWriter"]
