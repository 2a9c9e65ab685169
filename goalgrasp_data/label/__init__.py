"""``gg-data label``: the labelling tool's server side (Sec. IV and Fig. 1 of the paper).

The browser front end lives in ``annotate/`` (plain HTML/JS/CSS). This package holds the pure
functions behind it (``document``: label files, progress; ``views``: cross-view projections of a
front box, lifted 3D boxes, model pre-labels; ``interchange``: YOLO and COCO import and export),
the label store at the edge (``store``: atomic, revision-checked writes inside the captures
folder) and the web app (``app``: FastAPI + uvicorn, 127.0.0.1 by default).
"""
