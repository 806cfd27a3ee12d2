"""What travels over Zenoh: key expressions, versioned messages, the bus, inboxes, signing.

Also the operator's registry client. Imports ``common.perception``, ``common.data`` and the
helpers at the top of ``common``.
"""
