"""The package version, in one place (read by `jaxdrn.__init__`, checkpoint headers and hatch)."""

__version__ = "0.1.0"
