"""The data layer: R2R-format directories, scans as arrays, episodes, features, tokenizer, validation."""

from .dataset import DataDir
from .episodes import STANDARD_SPLITS, Episode, available_splits, load_split
from .errors import DataError, WriteError
from .scan import Scan

__all__ = ["DataDir", "DataError", "Episode", "Scan", "STANDARD_SPLITS", "available_splits", "load_split",
           "WriteError"]
