"""Dashboard logins: an API key exchanged for a signed, HttpOnly, SameSite session cookie.

A browser cannot send an ``X-API-Key`` header with a page's own image requests, so with
``public_read`` off the dashboard's login form takes a key once and answers with a cookie
that stands for it on every read (never for a write: writes still need the header, so a
cross-site form cannot act with a logged-in browser's rights).

The cookie is ``<role>.<expires>.<key id>.<signature>``: the role the key had, when the login
ends (Unix seconds), a keyed digest of the key (the key itself never leaves the server), and an
HMAC-SHA256 of the three under ``Settings.session_secret``. A cookie is honoured only while it
has not expired and the key it came from is still configured with that role, so removing a key
from the configuration ends its sessions.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time

__all__ = ["COOKIE", "SessionSigner"]

COOKIE = "defectfix_session"


class SessionSigner:
    """Issues and checks session cookie values.

    Parameters
    ----------
    secret : str, optional
        The signing key; default a random one for this process.
    max_age_s : int
        How long a session lasts.
    """

    def __init__(self, secret: str | None, max_age_s: int):
        self._secret = (secret or secrets.token_urlsafe(32)).encode()
        self.max_age_s = int(max_age_s)

    def _key_id(self, key: str) -> str:
        return hmac.new(self._secret, b"key:" + key.encode(), hashlib.sha256).hexdigest()[:32]

    def _sign(self, payload: str) -> str:
        return hmac.new(self._secret, b"session:" + payload.encode(), hashlib.sha256).hexdigest()

    def issue(self, key: str, role: str, *, now: float | None = None) -> str:
        """The cookie value of a login with `key`, whose role is `role`."""
        expires = int((time.time() if now is None else now) + self.max_age_s)
        payload = f"{role}.{expires}.{self._key_id(key)}"
        return f"{payload}.{self._sign(payload)}"

    def role(self, value: str | None, key_roles: dict[str, str], *, now: float | None = None) -> str | None:
        """The role a cookie value grants now, or None (missing, forged, expired or key removed)."""
        if not value or value.count(".") != 3:
            return None
        role, expires, key_id, signature = value.split(".")
        if not hmac.compare_digest(self._sign(f"{role}.{expires}.{key_id}"), signature):
            return None
        if not expires.isdigit() or int(expires) < (time.time() if now is None else now):
            return None
        for key, configured in key_roles.items():
            if configured == role and hmac.compare_digest(self._key_id(key), key_id):
                return role
        return None
