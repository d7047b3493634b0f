"""The participant's input, from the browser's websocket to the task's action.

* :mod:`app.input.channel` — the wire format (:class:`~app.input.channel.InputMessage`, the
  keyboard's key list), validation, rate limits and counters
  (:class:`~app.input.channel.InputChannel`), the newest sample for the control loop.
* :mod:`app.input.websocket` — the ``/input/{token}`` websocket endpoint and router.
* :mod:`app.input.mapping` — deadzones and the car / arm action maps per device;
  :class:`~app.input.mapping.BrowserInput`, the study runner's input source.

Import from those modules; this package re-exports nothing (the channel and the maps load no
FastAPI).
"""
