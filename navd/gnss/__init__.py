"""GNSS input: sources (gpsd, NMEA streams, fixes on CAN), parsing and sanity checks.

    nmea.NmeaParser        NMEA 0183 lines -> GnssFix, one per epoch
    gpsd.GpsdSource        gpsd's JSON protocol, in a thread, into a queue
    stream.NmeaStreamSource  a serial device, pipe or file of NMEA, in a thread, into a queue
    sanity.FixSanity       hard checks before the filter's gate
    can.CanFixDecoder      a fix carried on the CAN bus, through the car's DBC
    origin                 the local frame's origin: configured, else persisted in the state dir
"""
