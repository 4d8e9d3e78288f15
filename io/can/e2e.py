"""AUTOSAR E2E Profile 11 on every frame, by `autosar-e2e` (an independent implementation of the
AUTOSAR E2E library, with a C core): DataIDMode BOTH, header at offset 0, byte 0 the CRC-8 SAE
J1850 over the data ID (low byte, then high byte) and bytes 1..DLC-1, bits 8..11 the counter."""

from __future__ import annotations

from e2e.p11 import E2E_P11_DATAID_BOTH, e2e_p11_check, e2e_p11_protect

COUNTER_MODULO = 15  # Profile 11: counter values 0..14


def e2e_protect(data: bytearray | memoryview, data_id: int) -> None:
    """Write the Profile 11 CRC into byte 0 (the counter is already in place)."""
    e2e_p11_protect(data, data_id, data_id_mode=E2E_P11_DATAID_BOTH, increment_counter=False)


def e2e_check(data: bytes, data_id: int) -> bool:
    """The Profile 11 check of a received frame."""
    return e2e_p11_check(bytearray(data), data_id, data_id_mode=E2E_P11_DATAID_BOTH)
