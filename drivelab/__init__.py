"""drivelab: the command-line entry point that ties the car agent, the server and the trainer together."""
