"""The bag layer (no nodes): rosbag2 bags read and written (``rosbag2``), the CDR fast paths of the
fixed-layout messages (``cdr``), whole bags in bulk (``bulk``) and the recorder of the demo (``recorder``)."""
from .rosbag2 import (
    STORAGE_FORMATS, BagDecodeError, BagError, BagIssue, BagMessage, BagOpenError, BagReader, BagWriteError,
    BagWriter, TopicInfo, copy_topics, message_class, type_name)

__all__ = ['BagDecodeError', 'BagError', 'BagIssue', 'BagMessage', 'BagOpenError', 'BagReader', 'BagWriteError',
           'BagWriter', 'STORAGE_FORMATS', 'TopicInfo', 'copy_topics', 'message_class', 'type_name']
