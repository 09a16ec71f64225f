"""The API's routes, one module per resource: assess, streams, compare, health.

Every handler is `async def`, for one reason: the long polls (`GET /assess/{id}?wait=`,
`GET /compare/{id}?wait=`) hold up to ALVA_MAX_WAIT_S each, and thousands of them must wait on
the event loop (service/waiters.py), not each hold one of the thread pool's 40 threads. Being
async everywhere keeps one rule for the rest: blocking work (decoding frames, sync Redis, RQ's
enqueue) goes to the thread pool explicitly with `run_in_threadpool`, so nothing blocks the loop
and nothing hides in FastAPI's implicit threading of `def` handlers.
"""
