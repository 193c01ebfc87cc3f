"""GNSS input: sources (gpsd, NMEA streams, fixes on CAN), parsing and sanity checks.

    base.ThreadSource        what every threaded source shares: thread, queue, state, counters
    factory.make_sources     the sources of navd's ``gnss`` config section
    gpsd.GpsdSource          gpsd's JSON protocol, in a thread, into a queue
    stream.NmeaStreamSource  a serial device, pipe or file of NMEA, in a thread, into a queue
    nmea.NmeaParser          NMEA 0183 lines -> GnssFix, one per epoch (sentences: the fields)
    clock.GnssClock          a fix's UTC onto navd's clock
    sanity.FixSanity         hard checks before the filter's gate
    (fixes carried on the CAN bus are decoded with the car's other inputs: navd.io.can.decoder)
"""
