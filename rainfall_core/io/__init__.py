"""Input/output: bags (rosbags), PointCloud2 decoding, disdrometer logs, session manifests."""
