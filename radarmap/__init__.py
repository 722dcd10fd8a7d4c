"""radarmap: indoor mapping with a UE-centric mmWave radar and an EK-PHD filter."""
