"""The ``lrnavgeo`` Processing provider: one algorithm per lrnav-geo command."""
import os

from qgis.core import QgsProcessingProvider
from qgis.PyQt.QtGui import QIcon

from .runner import EXECUTABLE_SETTING


class LrnavGeoProvider(QgsProcessingProvider):
    def id(self):
        return "lrnavgeo"

    def name(self):
        return "lrnav-geo"

    def longName(self):  # noqa: N802
        return "lrnav-geo: imagery to navigation cost maps and robot routes"

    def icon(self):
        return QIcon(os.path.join(os.path.dirname(__file__), "icon.png"))

    def load(self):
        try:
            from processing.core.ProcessingConfig import ProcessingConfig, Setting
            ProcessingConfig.settingIcons[self.name()] = self.icon()
            ProcessingConfig.addSetting(Setting(
                self.name(), EXECUTABLE_SETTING,
                "lrnav-geo executable (empty: $LRNAV_GEO, else lrnav-geo on the PATH)", "",
                valuetype=Setting.FILE))
            ProcessingConfig.readSettings()
        except ImportError:  # Processing's Python side absent (plain qgis_process): settings unavailable
            pass
        self.refreshAlgorithms()
        return True

    def unload(self):
        try:
            from processing.core.ProcessingConfig import ProcessingConfig
            ProcessingConfig.removeSetting(EXECUTABLE_SETTING)
        except (ImportError, KeyError):
            pass

    def loadAlgorithms(self):  # noqa: N802
        from .algorithms import ALGORITHMS
        for cls in ALGORITHMS:
            self.addAlgorithm(cls())

    def supportedOutputRasterLayerExtensions(self):  # noqa: N802
        return ["tif"]

    def defaultRasterFileExtension(self):  # noqa: N802
        return "tif"

    def supportsNonFileBasedOutput(self):  # noqa: N802
        return False
