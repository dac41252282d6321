"""imu-panorama user interfaces: the ``imu-panorama`` CLI (:mod:`app.cli`) and the viser server.

Importing ``app`` does not import viser; only ``imu-panorama serve`` does.
"""
