"""Reader not yet available: detects nothing."""
NAME = "hifi3dface-folder"


def detect(paths):
    return False


def convert(paths, out, rotation_to_upright):
    raise NotImplementedError("hifi3dface-folder reader")
