"""Sensor sources: cameras (``camera``), phones (``phone``, served by ``phone_server``), LiDARs
(``lidar``), and scene / recording replay paced in real time (``replay``). Sources yield frames;
the ingest stages (``services.stages``) put them on the bus."""
