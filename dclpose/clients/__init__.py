"""Clients of the pose service: a typed library (sync and asyncio), a resumable batch CLI and evaluation.

- ``dclpose.clients.client``: ``PoseClient`` / ``AsyncPoseClient`` and the answer types (metres throughout).
- ``python -m dclpose.clients.batch``: a BOP split or a folder of frames -> BOP results CSV + JSONL journal.
- ``python -m dclpose.clients.evaluate``: a results CSV against the split's ground truth (model.evaluate's table).
"""

from dclpose.clients import client
from dclpose.clients.client import *  # noqa: F403 (the names in client.__all__)

__all__ = client.__all__
