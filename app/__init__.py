"""lidar-rainfall applications: the `rainfall` CLI, the FastAPI service and the viser viewer."""
