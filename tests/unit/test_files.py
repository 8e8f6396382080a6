"""files.open_regular: the one regular-file check of the config loader and the trace readers."""

import os

import pytest

from viresad.files import NotRegularFile, not_regular, open_regular


def test_a_regular_file_opens_read_only(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_text("backend: fake\n")
    fd = open_regular(path)
    try:
        assert os.read(fd, 100) == b"backend: fake\n"
        with pytest.raises(OSError):
            os.write(fd, b"x")
    finally:
        os.close(fd)


@pytest.mark.parametrize(
    ("make", "kind"),
    [
        (lambda p: os.mkfifo(p), "a FIFO"),
        (lambda p: p.mkdir(), "a directory"),
    ],
)
def test_a_fifo_or_directory_is_refused_without_blocking(tmp_path, make, kind):
    path = tmp_path / "thing"
    make(path)
    with pytest.raises(NotRegularFile, match=f"^is {kind}, not a regular file$"):
        open_regular(path)  # a FIFO opened for reading would block here
    assert not_regular(os.stat(path)) == f"is {kind}, not a regular file"


def test_a_character_device_is_refused():
    with pytest.raises(NotRegularFile, match="is a character device"):
        open_regular("/dev/null")


def test_a_missing_file_is_an_os_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        open_regular(tmp_path / "absent")
