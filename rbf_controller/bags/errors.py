"""The errors of the bags package: BagError and its kinds for reading, BagWriterError for writing.

A command prints a BagError's message and exits; so a message is one line that names the bag,
and whatever it quotes from the files (topic names, layout labels, joint names) is escaped by
`printable`.
"""

from __future__ import annotations

from collections.abc import Mapping


def printable(text: str) -> str:
    """`text` with every character that is not printable escaped (\\n, \\x1b, \\u2028, ...).

    Messages quote what files hold (topic names, layout labels, joint names): a label with a
    newline would break the one-line promise, and an escape sequence could drive the terminal.
    """
    if text.isprintable():
        return text
    return "".join(character if character.isprintable() else repr(character)[1:-1] for character in text)


class BagError(Exception):
    """A bag that cannot be read as asked; the message is one line and names the bag
    (anything unprintable it quotes from the files is escaped, see `printable`)."""

    def __init__(self, message: str, *args: object) -> None:
        super().__init__(printable(str(message)), *args)


class NothingReadable(BagError):
    """A bag whose files were all cut short before a single complete message (a crash at start)."""


class MissingTopic(BagError):
    """A bag without a topic that was asked for, or with no message on it.

    topic         the topic asked for
    found_topics  {topic: type} of what the bag has
    """

    def __init__(self, topic: str, found_topics: Mapping[str, str], message: str) -> None:
        super().__init__(message)
        self.topic = topic
        self.found_topics = dict(found_topics)


def one_line(text: object) -> str:
    """`text` (an exception, a YAML problem) with its line breaks and runs of spaces made one space."""
    return " ".join(str(text).split())


class BagWriterError(Exception):
    """A bag could not be created or written; the message says why."""


class BagWriteFailed(BagWriterError):
    """Writing the bag's file failed (`os_error` says how); the file ends after its last
    complete chunk and the bag takes no more messages."""

    def __init__(self, message: str, os_error: OSError | None = None):
        super().__init__(message)
        self.os_error = os_error
