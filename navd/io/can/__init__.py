"""navd's CAN layer: the car's frames in (``decoder``), navd's own frames out (``encoder``)."""

from navd.io.can.decoder import CarDecoder, DecoderStatus
from navd.io.can.encoder import NavdDecoder, NavdEncoder, NavdFrame, OutputSchedule

__all__ = ["CarDecoder", "DecoderStatus", "NavdDecoder", "NavdEncoder", "NavdFrame", "OutputSchedule"]
