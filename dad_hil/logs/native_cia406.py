"""Reading a native recording with a CiA 406 load encoder (``profile: native``, ``load_encoder.profile: cia406``).

:class:`EncoderNativeDecoder` is the native :class:`~dad_hil.logs.decode.VectorDecoder` with the
controller's rule for the encoder (:mod:`dad_hil.loop.native_cia406`) applied to each chunk
before it is decoded, so the cycle kernel of :mod:`dad_hil.logs.cycles` reads the law's load
angle from the encoder and ``analyze`` / ``replay --controller`` work unchanged:

* between two SYNCs, drive 1's first FEEDBACK and the encoder's first TPDO1 (0x6004) are one
  feedback: a FEEDBACK row at the later of the two. Its load position is the encoder's whole
  UNSIGNED32, carried beside the frame bytes into the decoded message (the 16-bit FEEDBACK field
  would lose the turns: a load that starts 2^15 counts or more from the encoder's zero, 0.7° on
  a 24-bit encoder, or moves that far in one cycle); the cycle kernel unwraps it over 32 bits,
  as the controller does. A FEEDBACK of drive 1 in a cycle without the encoder's TPDO1 is no
  feedback (the controller never completed it) and is dropped;
* every other frame of the encoder (NMT, SDO, EMCY, heartbeat, TPDO1s not used) is counted under
  its exported DBC name (:func:`dad_hil.wire.odrive.encoder_messages`), not as foreign;
* the rows from a chunk's last SYNC on wait for the next chunk (the pair may straddle it).
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np
from numpy.typing import NDArray

from dad_hil.config import Config
from dad_hil.logs.chunk import FrameChunk
from dad_hil.logs.decode import DecodedChunk, VectorDecoder
from dad_hil.wire.protocol import MessageKind, Protocol

__all__ = ["EncoderNativeDecoder"]

_SYNC_ID: Final = 0x080


class _EncoderLoadProtocol(Protocol):
    """The native protocol as such a log is read: drive 1's load positions are the encoder's
    32-bit values (the cycle kernel unwraps them over 32 bits), every frame as the DBC has it."""

    @property
    def load_position_bits(self) -> int:
        """The encoder's position value 0x6004 is UNSIGNED32."""
        return 32


class EncoderNativeDecoder(VectorDecoder):
    """The native decoder plus the CiA 406 encoder's frames (see the module docstring)."""

    def __init__(self, cfg: Config) -> None:
        super().__init__(_EncoderLoadProtocol.from_config(cfg))
        n = cfg.load_encoder.node_id
        self.encoder = n
        self._tpdo = 0x180 + n
        self._fb1 = self.proto.frame_id(MessageKind.FEEDBACK, cfg.drives[0].node_id)
        self._fb1_name = self.layout(MessageKind.FEEDBACK, cfg.drives[0].node_id).name
        self._names = {
            0x000: "NMT",
            0x080 + n: f"Encoder{n}_EMCY",
            0x180 + n: f"Encoder{n}_TPDO1",
            0x580 + n: f"Encoder{n}_SDO_RESPONSE",
            0x600 + n: f"Encoder{n}_SDO_REQUEST",
            0x700 + n: f"Encoder{n}_Heartbeat",
        }
        self._ids = np.array(sorted(self._names), np.uint32)
        self._carry: FrameChunk | None = None

    def decode(self, chunk: FrameChunk, *, count: bool = True) -> DecodedChunk:
        """Merge, hold back the last SYNC's rows, decode the rest."""
        whole = chunk if self._carry is None else FrameChunk.concat([self._carry, chunk])
        plain = ~(whole.is_error | whole.is_extended | whole.is_remote)
        syncs = np.flatnonzero(plain & (whole.arbitration_id == _SYNC_ID))
        cut = int(syncs[-1]) if len(syncs) else len(whole)
        self._carry = None if cut == len(whole) else whole.without(range(cut))
        return self._decode(whole.without(range(cut, len(whole))), count)

    def flush(self) -> DecodedChunk | None:
        """The rows held back from the last SYNC on (the end of the log)."""
        tail, self._carry = self._carry, None
        return None if tail is None else self._decode(tail, True)

    def _decode(self, c: FrameChunk, count: bool) -> DecodedChunk:
        merged, drop, load = self._merge(c)
        if count:
            enc = np.isin(c.arbitration_id, self._ids) & ~(c.is_error | c.is_extended)
            ids, cnt = np.unique(c.arbitration_id[enc], return_counts=True)
            for i, k in zip(ids.tolist(), cnt.tolist(), strict=True):
                name = self._names[i]
                self.stats.messages[name] = self.stats.messages.get(name, 0) + k
            self.stats.frames += len(drop)
        dc = super().decode(merged.without(drop.tolist()), count=count)
        fb1 = dc.messages.get(self._fb1_name)
        if fb1 is None:
            return dc
        raw = {**fb1.raw, "load_position": np.delete(load, drop)[fb1.rows]}
        messages = {**dc.messages, self._fb1_name: dataclasses.replace(fb1, raw=raw)}
        return dataclasses.replace(dc, messages=messages)

    def _merge(self, c: FrameChunk) -> tuple[FrameChunk, NDArray[np.int64], NDArray[np.int64]]:
        """(``c`` with each cycle's FEEDBACK of drive 1 at the later of the pair, the rows to drop:
        the encoder's frames and the FEEDBACK rows that were merged or unpaired, and per row of
        ``c`` the encoder's 32-bit position a FEEDBACK row of drive 1 carries)."""
        plain = ~(c.is_error | c.is_extended | c.is_remote)
        aid = c.arbitration_id
        seg = np.cumsum(plain & (aid == _SYNC_ID))  # the SYNC a row follows (0: none yet)
        fb = np.flatnonzero(plain & (aid == self._fb1) & (c.length == 8) & (seg > 0))
        tp = np.flatnonzero(plain & (aid == self._tpdo) & (c.length >= 4) & (seg > 0))
        _, first_fb = np.unique(seg[fb], return_index=True)
        _, first_tp = np.unique(seg[tp], return_index=True)
        f, p = fb[first_fb], tp[first_tp]
        both_f = np.isin(seg[f], seg[p])
        both_p = np.isin(seg[p], seg[f])
        f_pair, p_pair = f[both_f], p[both_p]  # one of each per segment, in segment order
        later = np.maximum(f_pair, p_pair)
        data = c.data.copy()
        data[later] = c.data[f_pair]
        data[later, 0:2] = c.data[p_pair, 0:2]  # the position's low 16 bits: FEEDBACK's load field
        # The whole UNSIGNED32 (little-endian bytes 0..3) for every FEEDBACK row of a paired cycle:
        # a repeated FEEDBACK there is completed with the same position by the controller.
        position = c.data[p_pair, 0:4].astype(np.int64) @ (np.int64(1) << np.arange(0, 32, 8, dtype=np.int64))
        load = np.zeros(len(aid), np.int64)
        paired = fb[np.isin(seg[fb], seg[p_pair])]
        load[paired] = position[np.searchsorted(seg[p_pair], seg[paired])]
        load[later] = position
        aid2 = aid.copy()
        aid2[later] = self._fb1
        length = c.length.copy()
        length[later] = 8
        dlc = c.dlc.copy()
        dlc[later] = 8
        enc = np.isin(aid, self._ids) & ~(c.is_error | c.is_extended)
        # Drop: every encoder frame but the merged rows, drive 1's FEEDBACK merged into a later
        # row, and the first one of a cycle without the encoder's TPDO1 (no feedback then).
        drop_mask = enc.copy()
        drop_mask[np.minimum(f_pair, p_pair)] = True
        drop_mask[fb[~np.isin(seg[fb], seg[p])]] = True  # drive 1's FEEDBACKs of a cycle with no TPDO1
        drop_mask[later] = False
        fields = {
            name: getattr(c, name)
            for name in ("timestamp", "is_extended", "is_remote", "is_error", "is_fd", "is_rx")
        }
        fields |= {name: getattr(c, name) for name in ("bitrate_switch", "error_state_indicator", "channel")}
        out = FrameChunk(
            **fields, arbitration_id=aid2, dlc=dlc, length=length, data=data, channels=c.channels
        )
        return out, np.flatnonzero(drop_mask), load
