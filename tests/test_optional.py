"""Optional dependencies fail only when used, with the install command in the message."""

import pytest

from mjbem._optional import require


def test_present_module_is_returned():
    import json

    assert require("json", "fem") is json


def test_missing_module_names_install_command():
    with pytest.raises(ImportError, match=r"mjbem_no_such_module.*pip install 'mjbem\[fem\]'"):
        require("mjbem_no_such_module", "fem")
