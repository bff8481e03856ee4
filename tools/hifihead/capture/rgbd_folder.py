"""Reader not yet available: detects nothing."""
NAME = "rgbd-folder"


def detect(paths):
    return False


def convert(paths, out, rotation_to_upright):
    raise NotImplementedError("rgbd-folder reader")
