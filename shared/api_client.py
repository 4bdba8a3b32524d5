"""A small client of the control plane's REST API (the demo, missions, scripts).

Standard library only, so any process can call the API without extra imports.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any


def call_api(base_url: str, token: str | None, method: str, path: str, body: dict | None = None,
             timeout: float = 10.0) -> tuple[int, Any]:
    """``(status, JSON body)`` of ``METHOD {base_url}/api/v1/{path}``. An HTTP error is
    returned, not raised; an unreachable control plane is status 0 with the reason."""
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    request = urllib.request.Request(
        f"{base_url.rstrip('/')}/api/v1/{path.lstrip('/')}", method=method,
        data=json.dumps(body).encode() if body is not None else None, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return response.status, json.load(response)
    except urllib.error.HTTPError as exc:
        try:
            return exc.code, json.load(exc)
        except ValueError:
            return exc.code, {"detail": exc.reason}
    except OSError as exc:
        return 0, {"detail": f"control plane unreachable: {exc}"}
