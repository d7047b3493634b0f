"""The participant's 3-D view, drawn by viser from a renderer-neutral scene.

* :mod:`app.viewer.geometry` — meshes for polygons, capsules and planes; quaternion helpers;
  :class:`~app.viewer.geometry.SceneBuildError`.
* :mod:`app.viewer.cameras` — the chase camera, the table camera of the Panda tasks, the view
  heading the arm's input map follows.
* :mod:`app.viewer.scene` — :class:`~app.viewer.scene.SceneView`: a scene built in a viser
  server, poses streamed to it, the goal marker.
* :mod:`app.viewer.server` — :class:`~app.viewer.server.LiveViewer`: one viser server per
  session.

Import from those modules; this package re-exports nothing, so importing one of them does not
load the others (the geometry and cameras need no viser).
"""
