"""navd's CAN layer: the car's frames in (``decoder``), navd's own frames out (``encoder``)."""

from .decoder import CarDecoder, DecoderStatus

__all__ = ["CarDecoder", "DecoderStatus"]
