"""Readers and writers at the edge of the core: bags, pose files, KITTI and folders, PointCloud2, scan files."""
