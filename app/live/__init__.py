"""Live facility mode on the app side: the service that ties a source, the streaming core, a
model, the disdrometer and the recorder together (``service``), and its 3D view (``viewer``).
The HTTP side is ``app.server.routers.live`` and the page ``static/live.html``."""
