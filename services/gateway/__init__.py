"""The gateway: REST, WebSocket, metrics, exports and the live viewer of the running system.

``app`` is the app factory and the ``freecap run gateway`` entry point; ``state`` the live state
(one Zenoh session, a worker thread); one router module per domain (``health``, ``cameras``,
``persons``, ``mesh``, ``ws``, ``viewer``, ``metrics``, ``export``); ``static/`` the viewer's files.
"""
