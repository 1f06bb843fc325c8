"""protege: a robot team in which a new robot learns soccer by watching teammates."""

__version__ = "0.1.0"
