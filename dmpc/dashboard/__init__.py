"""``dmpc dashboard``: a live web page of a running building, fed from its bus, and the same page
over a finished run directory or record, with a time slider.

- :mod:`.view`: the page's state, folded from bus messages (pydantic models for what the page gets);
- :mod:`.feed`: the live observer on the bus (callbacks that only copy, a fold thread);
- :mod:`.hub`: a bounded, drop-oldest queue per connected page;
- :mod:`.sources`: a record or a run directory read back into the same view;
- :mod:`.server`: the starlette application on uvicorn, ``main`` and ``main_finished``;
- ``static/``: the page (plain JavaScript) and the vendored uPlot (``static/vendor/VENDORED.md``).

starlette and uvicorn are the ``dashboard`` extra (``pip install 'dmpc[dashboard]'``); only
:mod:`.server` imports them, and no process of a run (zone, plant, coordinator) imports this package.
"""
