"""Reader not yet available: detects nothing."""
NAME = "record3d"


def detect(paths):
    return False


def convert(paths, out, rotation_to_upright):
    raise NotImplementedError("record3d reader")
