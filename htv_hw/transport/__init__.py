"""The links to the microcontroller: serial framing (:mod:`.framing`, :mod:`.serial_hal`),
CAN (:mod:`.can_codec`, :mod:`.can_hal`, the DBC ``htv.dbc``), their message layouts
(:mod:`.messages`), and software ports to run them on (:mod:`.pty`, :mod:`.slcan_emulator`)."""

__all__: list[str] = []  # the API is in the modules
