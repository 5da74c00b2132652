"""The shared core of drivelab: what the car, the server and the trainer all speak.

- `types`: Command, Observation, the CarBackend / Pilot / Clock protocols and the backend capabilities;
- `errors`: the one error base, whose subclasses carry their websocket close code and HTTP status;
- `wire`: the car <-> server protocol; `viewer`: the dashboard <-> server protocol;
- `recording`: the on-disk session format (frames and events);
- `artifact`: the model artifact (model.onnx + card.json).

It imports none of car_agent, server, trainer or the simulator, and nothing heavier than numpy and
pydantic, so the car-only install carries it.
"""
