"""KITTI-layout I/O, calibration, data sets, samples and the bird's-eye-view encoding."""
