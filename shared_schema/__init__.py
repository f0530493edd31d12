"""Messages, codec, key expressions and the class table. No I/O beyond bytes."""

from .classes import CLASS_NAMES, CLASSES, LANDING_PRIORITY, NUM_CLASSES, class_table_digest
from .codec import Message, SchemaError, decode, decode_as, encode, registry
from .keys import TOPICS, Keys, Topic

SCHEMA_VERSION = 1

__all__ = [
    "CLASSES", "CLASS_NAMES", "LANDING_PRIORITY", "NUM_CLASSES", "SCHEMA_VERSION", "TOPICS",
    "Keys", "Message", "SchemaError", "Topic", "class_table_digest", "decode", "decode_as",
    "encode", "registry",
]
