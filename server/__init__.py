"""kinegait tele-rehabilitation server: encrypted patient records, visits and a clinician viewer.

Install with the ``server`` extra. Start with ``kinegait serve``; administer with
``kinegait server ...``. The app factory is :func:`kinegait.server.app.create_app`.
"""
