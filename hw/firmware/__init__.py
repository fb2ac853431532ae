"""The FlexLink reference firmware (C sources) and its build helpers (``hw.firmware.build``).

Layout: ``src/`` portable protocol core (flexlink_proto, flexlink_device), ``flexlink_mega/``
the Arduino Mega 2560 board (sketch + board constants), ``host/`` the gcc test harness,
``vectors/`` the test vectors shared with the Python driver.
"""
