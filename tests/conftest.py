"""Shared test setup: Warp without its banner, on the CPU device (CI has no GPU).

Set WARP_TUMBLER_TEST_DEVICE=cuda:0 to run the same tests on a GPU.
"""

import os

import pytest
import warp as wp

wp.config.log_level = wp.LOG_ERROR  # no banner or per-module compile lines
wp.init()

TEST_DEVICE = os.environ.get("WARP_TUMBLER_TEST_DEVICE", "cpu")


@pytest.fixture(scope="session")
def device():
    return TEST_DEVICE
