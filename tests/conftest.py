"""Fixtures shared by several test files."""

import pytest


@pytest.fixture(scope="session")
def deploy_backend(tmp_path_factory):
    """The real tiny ``MobileVLAPolicy`` (random init) behind a server backend."""
    from mobilevla.deploy.backends import MobileVLABackend
    from mobilevla.deploy.testing import build_tiny_checkpoint

    ckpt = build_tiny_checkpoint(tmp_path_factory.mktemp("deploy") / "tiny")
    return MobileVLABackend.from_checkpoint(str(ckpt))
