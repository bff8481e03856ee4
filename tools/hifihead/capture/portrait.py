"""Reader not yet available: detects nothing."""
NAME = "portrait"


def detect(paths):
    return False


def convert(paths, out, rotation_to_upright):
    raise NotImplementedError("portrait reader")
