"""The drivelab lab server: FastAPI app (create_app), car hub, recording sessions, REST and websockets."""
