"""encode() packs a message's validated fields directly (no model_dump copy) with a reused packer per
thread: the bytes must stay those of the documented wire format, msgpack of ``model_dump()``."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from test_messages import sample_messages

from dmpc.messages import decode, encode, pack
from dmpc.messages.codec import _pack_array


@pytest.mark.parametrize("message", sample_messages(), ids=lambda m: m.kind)
def test_encode_gives_the_bytes_of_model_dump(message):
    assert encode(message) == msgpack.packb(message.model_dump(), default=_pack_array)
    assert encode(decode(encode(message))) == encode(message)


def test_a_failed_pack_leaves_the_reused_packer_clean():
    with pytest.raises(TypeError, match="cannot pack a object"):
        pack({"a": [1, object()]})
    assert pack({"b": np.arange(3.0)}) == msgpack.packb({"b": np.arange(3.0)}, default=_pack_array)
