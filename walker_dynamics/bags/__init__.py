"""The bag layer: rosbag2 bags read (``reader``) and written (``writer``) as rclpy messages, their records
and errors (``records``), message types (``message_types``), QoS (``qos``), the salvage of damaged
storage files (``salvage``), the CDR fast paths of the fixed-layout messages (``cdr``), whole bags in bulk
(``bulk``, ``mcap_writer``) and the demo's recording node (``recorder``)."""
from .reader import BagReader
from .records import STORAGE_FORMATS, BagDecodeError, BagError, BagIssue, BagMessage, BagOpenError, BagWriteError, \
    TopicInfo
from .message_types import message_class, type_name
from .writer import BagWriter, copy_topics

__all__ = ['BagDecodeError', 'BagError', 'BagIssue', 'BagMessage', 'BagOpenError', 'BagReader', 'BagWriteError',
           'BagWriter', 'STORAGE_FORMATS', 'TopicInfo', 'copy_topics', 'message_class', 'type_name']
