"""The digest a results file carries of its own content, so that an edited or damaged one is
refused when read (as checkpoints and demo files are by theirs)."""

from __future__ import annotations

import hashlib
import json
from typing import Any

#: the key under which a results file carries the digest of the rest of its content
RESULTS_DIGEST = "sha256"


def digest(res: dict[str, Any]) -> str:
    body = {k: v for k, v in res.items() if k != RESULTS_DIGEST}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def sealed(res: dict[str, Any]) -> dict[str, Any]:
    """`res` (a results file's content), as a reader will load it, with the digest of the rest."""
    res = json.loads(json.dumps(res))
    return {**res, RESULTS_DIGEST: digest(res)}


def intact(res: Any) -> bool:
    """Whether a loaded results file matches its digest (files from before digests have none)."""
    return not (isinstance(res, dict) and RESULTS_DIGEST in res and res[RESULTS_DIGEST] != digest(res))
