"""Example third-party view transforms for bevkit, registered through the ``bevkit.transforms`` entry points.

Importing this package imports no transform; bevkit loads ``bevkit_plugins.ipm`` only when
``transform=ipm`` is selected.
"""

__version__ = "0.1.0"
