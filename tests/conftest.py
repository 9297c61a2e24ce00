"""Every test runs with the disk caches (``texterity_jax.cache``) in a temporary folder of the session, never
the user's: the ``texterity`` command turns them on in ``$TEXTERITY_CACHE_DIR``."""

from __future__ import annotations

import pytest

from texterity_jax import cache


@pytest.fixture(scope="session", autouse=True)
def session_cache_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("texterity_cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(cache.ENV, str(folder))
        yield folder
