"""The five stage services of the live system, one process each (``freecap run SERVICE``), in data
order: ``lidar_ingest`` and ``camera_ingest`` (sources -> bus), ``matcher`` (camera people -> LiDAR
tracks, camera pose), ``fuser`` (LiDAR + camera views -> 3D joints), ``solver`` (joints -> SMPL)."""
