"""lvmd: a distributed Large-Volume Metrology daemon.

Drivers turn device bytes into `lvm.obs/1` observations, the zenoh bus carries them, and the
fusion loop turns them into `lvm.point/1` points with honest covariance (see docs/wire-format.md).
"""

__version__ = "0.1.0"
