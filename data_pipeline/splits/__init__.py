"""The standard KITTI raw split files, shipped as data (see README.md in this folder), and their
names.

Owns the mapping from a split's name to its file, so that `dfpnet-eval --split=eigen` and the KITTI
raw reader's `DataConfig.test_split_file="eigen"` take a name where they take a path. Nothing here
imports TensorFlow.
"""

import os

_DIRECTORY = os.path.dirname(os.path.abspath(__file__))

# name -> file under this folder (README.md: what each lists and where it comes from).
SPLITS = {
    "eigen": "eigen/test_files.txt",
    "eigen_benchmark": "eigen_benchmark/test_files.txt",
    "eigen_zhou_train": "eigen_zhou/train_files.txt",
    "eigen_zhou_val": "eigen_zhou/val_files.txt",
}


def split_path(name_or_path: str) -> str:
    """The file of a shipped split given its name, or `name_or_path` itself when that is an existing
    file.

    A name wins over a file of the same name in the working directory (write `./eigen` for that
    file).

    Args:
        name_or_path: a key of `SPLITS`, or the path of a split file.

    Returns:
        The path of the split file.

    Raises:
        FileNotFoundError: `name_or_path` is neither a shipped split's name nor an existing file.
    """
    if name_or_path in SPLITS:
        return os.path.join(_DIRECTORY, SPLITS[name_or_path])
    if os.path.isfile(name_or_path):
        return name_or_path
    raise FileNotFoundError(
        f"split {name_or_path!r} is neither a shipped split ({', '.join(SPLITS)}) nor an "
        "existing split file (lines like '2011_09_26/2011_09_26_drive_0002_sync 69 l')"
    )
