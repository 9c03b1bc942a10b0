"""console: the surgeon's console, one web page served by a Zenoh client of the system.

It shows the live scene and wrist cameras with the tip and light-centre overlays and the planned
and travelled path, the stage and progress, every service's liveliness, the live spectrum and the
intensity over time; it sends the same ``Target`` as ``drs line`` (drawn with the mouse), aborts a
line, and engages and (with a confirmation) releases the latched e-stop. See ``docs/console.md``.

Pure core (:mod:`.core`: state, command checks, access, command log) and a thin I/O shell
(:mod:`.service`: the bus; :mod:`.web`: the HTTP/WebSocket server).
"""
