"""tval bench: the vehicle, road, driver and sensors that stand in for the car."""
