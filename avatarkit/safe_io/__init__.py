"""Reading untrusted files as data: the restricted unpickler (model files), npy/npz with
their headers checked before any array is read, and the checks that torch files loaded
with ``weights_only=True`` hold tensors of the declared sizes. Every package that reads a
file from disk reads it through here."""
