"""Live console sessions: the streaming protocol and the clients the service runs itself
(a simulated participant, a replay of a stored bundle)."""
