"""The robot room: the PyBullet facade, the robot constants of the certificate, geometry."""
