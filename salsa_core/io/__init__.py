"""ROS-free I/O: PointCloud2 bytes <-> numpy (pointcloud2), ROS 2 bags (rosbag), KITTI scans
(kitti), PCD files (pcd) and trajectory files (trajectory). Import the submodule you need."""
