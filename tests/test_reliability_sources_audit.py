"""What ``hift track SOURCE`` reads: frame folders (order, hidden files, two files for one frame),
image files (EXIF orientation, 16-bit), videos with a damaged frame, streams that do not answer
or end, and sources that are written wrongly (a URL scheme typo, a stray space)."""

import functools
import http.server
import socket
import struct
import threading
import time
import tracemalloc

import cv2
import numpy as np
import pytest

import hift.io.frames as frames
from hift.cli.main import main
from hift.errors import FrameError, InputError
from hift.io.frames import FrameSource, list_frames, read_image, to_bgr_uint8


def _write(path, value, size=(24, 32)):
    cv2.imwrite(str(path), np.full((*size, 3), value, np.uint8))


def test_frames_are_in_the_order_a_file_browser_shows_not_string_order(tmp_path):
    for number in (1, 2, 10, 11):
        _write(tmp_path / f"{number}.png", number * 10)
    assert [p.name for p in list_frames(tmp_path)] == ["1.png", "2.png", "10.png", "11.png"]
    values = [int(frame[0, 0, 0]) for _, frame in FrameSource(tmp_path)]
    assert values == [10, 20, 100, 110]


def test_hidden_files_beside_the_frames_are_not_read_as_frames(tmp_path):
    for number in (1, 2):
        _write(tmp_path / f"{number:04d}.jpg", 100)
    (tmp_path / "._0001.jpg").write_bytes(b"\x00\x05\x16\x07 macOS resource fork")  # not an image
    assert [p.name for p in list_frames(tmp_path)] == ["0001.jpg", "0002.jpg"]
    sequence = tmp_path / "seq"
    (sequence / "img").mkdir(parents=True)
    (sequence / ".thumb.png").write_bytes(b"x")  # a hidden file beside img/ does not hide img/
    _write(sequence / "img" / "0001.png", 50)
    assert FrameSource(sequence).files == [sequence / "img" / "0001.png"]


@pytest.mark.parametrize("names", [("1.jpg", "01.png"), ("0001.jpg", "0001.PNG")])
def test_two_files_for_one_frame_are_refused_not_both_tracked(tmp_path, names):
    for name in names:
        _write(tmp_path / name, 10)
    _write(tmp_path / "0002.jpg", 10)
    with pytest.raises(InputError, match="same frame"):
        list_frames(tmp_path)


def _exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """``jpeg`` with an APP1 EXIF segment holding only the orientation tag (as cameras write it)."""
    ifd = b"MM\x00\x2a\x00\x00\x00\x08" + struct.pack(">H", 1) + struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0)
    body = b"Exif\x00\x00" + ifd + b"\x00\x00\x00\x00"
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + jpeg[2:]


def test_an_exif_rotated_jpeg_is_read_as_viewers_show_it(tmp_path):
    image = np.zeros((40, 80, 3), np.uint8)
    image[:, :20] = (0, 0, 255)  # a red strip at the left of the stored pixels
    path = tmp_path / "portrait.jpg"
    path.write_bytes(_exif_orientation(cv2.imencode(".jpg", image)[1].tobytes(), 6))  # 6: turn 90 degrees clockwise
    frame = read_image(path)
    assert frame.shape == (80, 40, 3)  # upright, as the user sees it and gives --init on
    assert frame[5, 20, 2] > 200 and frame[70, 20, 2] < 50  # the strip is now at the top
    np.testing.assert_array_equal(frame, cv2.imread(str(path)))
    # what the decoding flags keep as before: alpha dropped, gray replicated, 16 bits scaled by 257
    cv2.imwrite(str(tmp_path / "rgba.png"), np.dstack([image, np.full((40, 80), 90, np.uint8)]))
    cv2.imwrite(str(tmp_path / "c16.png"), image.astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "g16.png"), np.full((40, 80), 65535, np.uint16))
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.png"), image)
    np.testing.assert_array_equal(read_image(tmp_path / "c16.png"), image)
    assert read_image(tmp_path / "g16.png").shape == (40, 80, 3) and (read_image(tmp_path / "g16.png") == 255).all()


def test_a_16_bit_frame_is_converted_without_a_4_byte_copy_of_it():
    image = np.random.default_rng(0).integers(0, 65536, (300, 400, 3)).astype(np.uint16)
    tracemalloc.start()
    try:
        converted = to_bgr_uint8(image)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(converted, (image.astype(np.int64) // 257).astype(np.uint8))
    assert peak < 1.75 * image.nbytes, peak  # a uint32 copy alone is 2 x (a 4000x3000 frame: 144 MB)


def _mjpeg(path, count=10, damaged=()):
    """An MJPEG AVI whose frame i is a flat i * 20; the JPEG data of the ``damaged`` frames zeroed."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    for index in range(count):
        writer.write(np.full((24, 32, 3), index * 20, np.uint8))
    writer.release()
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data) - 2) if data[i:i + 3] == b"\xff\xd8\xff"]
    assert len(starts) == count
    for index in damaged:
        data[starts[index]:starts[index] + 200] = bytes(200)
    path.write_bytes(bytes(data))
    return path


def test_a_damaged_frame_inside_a_video_is_a_bad_frame_and_the_later_frames_keep_their_numbers(tmp_path):
    source = FrameSource(_mjpeg(tmp_path / "clip.avi", damaged=(4,)))
    items = list(source)
    assert [index for index, _ in items] == list(range(10))
    assert isinstance(items[4][1], FrameError) and items[4][1].index == 4
    assert [abs(int(frame[0, 0, 0]) - index * 20) <= 3 for index, frame in items if index != 4] == [True] * 9
    assert source.warning == ""


def test_hift_track_stops_at_a_damaged_video_frame_with_exit_1_and_skips_it_on_request(tmp_path, random_checkpoint,
                                                                                       capsys):
    video = _mjpeg(tmp_path / "clip.avi", damaged=(4,))
    base = ["track", str(video), "--init", "8,6,12,10", "--weights", str(random_checkpoint), "--device", "cpu",
            "--quiet", "--threads", "1"]
    assert main([*base, "--boxes", str(tmp_path / "a.txt")]) == 1
    err = capsys.readouterr().err
    assert "frame 4" in err and "does not decode" in err and "Traceback" not in err
    assert len((tmp_path / "a.txt").read_text().splitlines()) == 4
    assert main([*base, "--boxes", str(tmp_path / "b.txt"), "--skip-bad-frames"]) == 0
    assert len((tmp_path / "b.txt").read_text().splitlines()) == 10  # one box per frame of the video
    assert "1 bad frames skipped" in capsys.readouterr().out


def test_a_video_whose_first_frame_does_not_decode_says_so(tmp_path):
    with pytest.raises(InputError, match="first frame of this video does not decode"):
        FrameSource(_mjpeg(tmp_path / "clip.avi", damaged=(0,)))


@pytest.fixture
def silent_server():
    """A TCP port that accepts connections and never answers."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    accepted = []
    threading.Thread(target=lambda: [accepted.append(server.accept()) for _ in range(8)], daemon=True).start()
    yield server.getsockname()[1]
    server.close()


@pytest.mark.parametrize("scheme", ["http", "rtsp"])
def test_a_stream_that_does_not_answer_is_an_input_error_after_the_stream_timeout(silent_server, scheme, monkeypatch):
    monkeypatch.setattr(frames, "STREAM_TIMEOUT_S", 1.0)
    start = time.perf_counter()
    with pytest.raises(InputError, match="within 1 s"):
        FrameSource(f"{scheme}://127.0.0.1:{silent_server}/live")
    assert time.perf_counter() - start < 8  # OpenCV's own default waits 30 s


def test_a_stream_that_ends_says_how_many_frames_came(tmp_path):
    writer = cv2.VideoWriter(str(tmp_path / "v.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (32, 24))
    for _ in range(5):
        writer.write(np.zeros((24, 32, 3), np.uint8))
    writer.release()
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        source = FrameSource(f"http://127.0.0.1:{server.server_address[1]}/v.mp4")
        assert len(list(source)) == 5
        source.close()
    finally:
        server.shutdown()
        server.server_close()
    assert "no more frames after 5" in source.warning


@pytest.mark.parametrize("text, needle", [("rstp://camera/live", "did you mean rtsp://"),
                                          ("htps://host/clip.mp4", "did you mean https://"),
                                          ("rtsp:/camera/live", "rtsp:/camera/live: not a stream URL"),
                                          ("file:///tmp/clip.mp4", "give the file's path itself")])
def test_a_mistyped_url_is_said_as_such_not_as_a_missing_file(text, needle):
    with pytest.raises(InputError, match=needle.replace(".", r"\.")):
        FrameSource(text)


def test_sources_that_only_look_like_cameras_are_input_errors(tmp_path, monkeypatch):
    with pytest.raises(InputError, match="no such file"):
        FrameSource("\u00b2")  # a digit to str.isdigit, not to int()
    monkeypatch.chdir(tmp_path)
    (tmp_path / "0").mkdir()
    _write(tmp_path / "0" / "1.png", 10)
    with pytest.raises(InputError, match=r"both a camera index and a file or folder here; give \./0"):
        FrameSource("0")
    assert FrameSource("./0").kind == "folder"


def test_a_source_with_a_stray_space_names_the_path_that_exists(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write(tmp_path / "one frame é.png", 10)
    assert FrameSource("one frame é.png").kind == "image"  # spaces and non-ASCII in the name itself
    with pytest.raises(InputError, match="without the spaces, exists"):
        FrameSource("one frame é.png ")
