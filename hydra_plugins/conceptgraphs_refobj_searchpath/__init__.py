"""Hydra search-path plugin: makes this package's config groups visible to every Hydra app.

Installed with the package, it appends ``pkg://conceptgraphs_refobj.conf`` to the
search path of any Hydra application, so a host such as ConceptGraphs'
``rerun_realtime_mapping`` composes ``+refine=on`` without editing its own configs.
``hydra_plugins`` itself is a namespace package (no ``__init__.py``), as Hydra requires.
"""

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

PROVIDER = "conceptgraphs_refobj"
PATH = "pkg://conceptgraphs_refobj.conf"


class ConceptGraphsRefobjSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider=PROVIDER, path=PATH)
