"""BOP dataset format: models, scenes (camera, ground truth, images) and results CSVs.

Readers return metres; writers take metres and write BOP's millimetres. See
https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md.
"""

from dclpose.core.bop import models, results, scene
from dclpose.core.bop._io import bop_json_text, load_json
from dclpose.core.bop.models import *  # noqa: F403 (the names in models.__all__)
from dclpose.core.bop.results import *  # noqa: F403 (the names in results.__all__)
from dclpose.core.bop.scene import *  # noqa: F403 (the names in scene.__all__)
from dclpose.core.fileio import atomic_write_text

# each module's public names, and the JSON/file helpers the modules share
__all__ = [*models.__all__, *scene.__all__, *results.__all__, "atomic_write_text", "bop_json_text", "load_json"]
