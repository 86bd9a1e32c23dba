"""The ``lrnav-geo`` command line (installed as the import package ``geonav_cli``)."""
