"""hal.paramreq: the host's ParamReq encoder and ParamAns check, held to cantools and hal.e2e."""

from __future__ import annotations

import pytest

from hal.codec import CodecSet
from hal.dbc import load_database
from hal.e2e import E2EChecker, E2EProtector, E2EStatus
from hal.param_table import by_name
from hal.paramreq import ParamAnsRx, ParamReqTx
from hal.protocol_enums import ParamOp, ParamResult

DB = load_database()


@pytest.fixture(scope="module")
def codecs():
    return CodecSet.from_dbc()


def test_a_request_is_what_cantools_decodes_and_passes_the_firmwares_e2e_check(codecs):
    tx = ParamReqTx(codecs)
    fw = E2EChecker(codecs["ParamReq"])
    pid = by_name("kp_vel_nms_per_m").id
    for i, (op, value) in enumerate(((ParamOp.GET, 0.0), (ParamOp.SET, 8.7), (ParamOp.LIST, 0.0))):
        msg = tx.encode(op, pid, value)
        d = DB.decode_message("ParamReq", bytes(msg.data), decode_choices=False)
        assert (d["ParamReq_Op"], d["ParamReq_Id"], d["ParamReq_Seq"], d["ParamReq_Alive"]) == (op, pid, i, i)
        assert d["ParamReq_Value"] == pytest.approx(value, rel=1e-7)
        assert fw.check(msg.data) == (E2EStatus.INITIAL if i == 0 else E2EStatus.OK)
    bad = bytearray(tx.get(pid).data)
    bad[5] ^= 0x01
    assert fw.check(bad) == E2EStatus.WRONG_CRC


def test_an_answer_is_checked_and_decoded(codecs):
    ans = codecs["ParamAns"]
    prot = E2EProtector(ans)
    rx = ParamAnsRx(codecs)
    pid = by_name("ki_vel_nm_per_m").id
    msg = ans.encode(0, 0, int(ParamResult.APPLIED), pid, 7, 2.0)
    prot.protect(msg.data)
    a = rx.check(msg.data)
    assert a.valid and a.result == ParamResult.APPLIED and (a.id, a.seq, a.value) == (pid, 7, 2.0)
    assert a.name == "ki_vel_nm_per_m" and not a.refused
    assert a.describe() == "KI_VEL_NM_PER_M = 2 APPLIED (seq 7)"
    assert rx.check(msg.data).e2e == E2EStatus.REPEATED  # the same frame again
    msg = ans.encode(0, 0, int(ParamResult.OUT_OF_RANGE), pid, 8, 2.0)
    prot.protect(msg.data)
    msg.data[0] ^= 0xFF
    a = rx.check(msg.data)
    assert not a.valid and a.e2e == E2EStatus.WRONG_CRC and a.refused
