"""The plugin object QGIS starts: registers the Processing provider (GUI and ``qgis_process`` alike)."""
from qgis.core import QgsApplication


class LrnavGeoPlugin:
    def __init__(self, iface):
        self.iface = iface
        self.provider = None

    def initProcessing(self):  # noqa: N802 - QGIS's name; called by qgis_process and by initGui
        from .provider import LrnavGeoProvider
        if self.provider is None:
            self.provider = LrnavGeoProvider()
            QgsApplication.processingRegistry().addProvider(self.provider)

    def initGui(self):  # noqa: N802
        self.initProcessing()

    def unload(self):
        if self.provider is not None:
            QgsApplication.processingRegistry().removeProvider(self.provider)
            self.provider = None
