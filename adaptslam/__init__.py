"""AdaptSLAM edge testbed: shared configuration, data paths and the `adaptslam` CLI."""

__version__ = "0.1.0"
