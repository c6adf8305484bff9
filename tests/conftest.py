import os

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A test PKI for the OPC UA transport: the controller's pair and trust list, the sorter's
    and the page's client pairs, and a stranger the controller does not trust."""
    pytest.importorskip("asyncua")
    from runtime.link.certs import make_test_pki
    d = tmp_path_factory.mktemp("pki")
    make_test_pki(str(d))
    return str(d)
