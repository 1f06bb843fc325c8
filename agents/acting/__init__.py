"""Acting: the learned repertoire and the situation -> the next primitive."""
