"""The 1 kHz loop in a process of its own, and the server's side of it.

    process.py   the loop process: scheduling, the tick loop against absolute deadlines (or
                 woken by the bike's sensor frames), commands at tick boundaries, supervision
    engine.py    one tick: read → estimator + law + limiter (controller.loop) → write → publish
    pacing.py    when a tick starts: clock deadlines, free-running, or the sensor frame
    scheduling.py  what the loop's processes ask of the OS (SCHED_FIFO, affinity, locked memory)
    estop_wire.py  the e-stop port's socket to the loop (server/api/estop_port.py serves the port)
    shm.py       the shared memory: telemetry, timing, events, status, raw CAN frames
    messages.py  the command channel's messages and acknowledgements
    client.py    LoopClient: starts and supervises the process, sends commands, reads the rings
    changes.py   turning a request into a configuration: validation, the GET /api/config body
    verdict.py   the stability guard's analysis of a configuration and the refusal it gives
    stability_guard.py  that analysis served cached, in a worker process off the server's GIL
    pump.py      the server-side reader that hands telemetry to recorders and capture
"""
