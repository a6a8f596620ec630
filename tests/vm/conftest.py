"""The VM stage first: it is the suite's longest test (minutes of QEMU TCG), so it starts at once on one
xdist worker while the other worker runs the host tests, instead of starting last and running alone."""

from __future__ import annotations

import pytest

VM_TEST = "test_vm.py::test_guest_suite_on_real_vcan"


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    vm = [it for it in items if it.nodeid.endswith(VM_TEST)]
    if vm:
        items[:] = vm + [it for it in items if not it.nodeid.endswith(VM_TEST)]
