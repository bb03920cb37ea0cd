"""A synthetic driving world that writes datasets in the exact nuScenes on-disk format.

Pipeline: ``scenarios`` builds a highway-env road network and traffic, ``expert`` drives the ego,
``simulate`` logs a scene, ``render`` / ``lidar`` make the sensor data, ``mapexport`` turns the road
network into the nuScenes map expansion, ``writer`` assembles the 13 tables and ``generate``
orchestrates a whole dataset (``echop synth``).
"""
