"""The wire contract: one module per message family, all msgpack maps with a schema version.

``shared.schemas.codec`` encodes and strictly decodes them; docs/interfaces.md documents them.
"""
