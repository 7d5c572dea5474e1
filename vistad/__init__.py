"""vistad: the open controller for fluoroscopy-guided navigation of magnetic microrobots."""

__version__ = "0.1.0"
