"""lrnav-geo QGIS plugin: a Processing provider whose algorithms call the ``lrnav-geo`` command."""


def classFactory(iface):  # noqa: N802 - QGIS's name
    from .plugin import LrnavGeoPlugin
    return LrnavGeoPlugin(iface)
