"""Real-encoder JPEGs for the truncation check (embed-server/src/images/jpeg.rs).

Usage: .venv/bin/python embed-server/tests/data/jpeg/make_jpegs.py

Writes, with Pillow, beside this script:

  exif_thumbnail.jpg  a 96x64 baseline JPEG whose EXIF (APP1) carries a
                      whole 32x24 thumbnail JPEG in IFD1 and an orientation
                      tag, as camera files do: the thumbnail holds its own
                      FF D8 ... FF DA ... FF D9.
  progressive.jpg     a 96x64 progressive JPEG (several scans, tables
                      between them) with restart markers.

Both are committed; the tests cut them to make truncated files.
"""

import io
import struct
from pathlib import Path

from PIL import Image

HERE = Path(__file__).resolve().parent


def picture(w, h):
    img = Image.new("RGB", (w, h))
    img.putdata([((x * 5) % 256, (y * 7) % 256, ((x ^ y) * 3) % 256) for y in range(h) for x in range(w)])
    return img


def exif_with_thumbnail(thumbnail: bytes) -> bytes:
    """A little-endian TIFF block: IFD0 with Orientation=6, IFD1 pointing at
    the thumbnail (JPEGInterchangeFormat, ...Length), then the thumbnail."""
    header = b"II*\x00" + struct.pack("<I", 8)

    def ifd(entries, next_offset):
        out = struct.pack("<H", len(entries))
        for tag, typ, count, value in entries:
            out += struct.pack("<HHII", tag, typ, count, value)
        return out + struct.pack("<I", next_offset)

    ifd0_size = 2 + 12 * 1 + 4
    ifd1_offset = 8 + ifd0_size
    ifd1_size = 2 + 12 * 2 + 4
    thumb_offset = ifd1_offset + ifd1_size
    # Orientation is SHORT (type 3): the value sits in the low bytes.
    ifd0 = ifd([(0x0112, 3, 1, 6)], ifd1_offset)
    ifd1 = ifd([(0x0201, 4, 1, thumb_offset), (0x0202, 4, 1, len(thumbnail))], 0)
    return b"Exif\x00\x00" + header + ifd0 + ifd1 + thumbnail


def main():
    thumb = io.BytesIO()
    picture(32, 24).save(thumb, "JPEG", quality=80)
    exif = exif_with_thumbnail(thumb.getvalue())
    picture(96, 64).save(HERE / "exif_thumbnail.jpg", "JPEG", quality=90, exif=exif)
    # Pillow's restart_marker_rows adds DRI and RSTn markers to the scans.
    picture(96, 64).save(HERE / "progressive.jpg", "JPEG", quality=90, progressive=True, restart_marker_rows=1)
    for name in ["exif_thumbnail.jpg", "progressive.jpg"]:
        data = (HERE / name).read_bytes()
        print(name, len(data), "bytes,", data.count(b"\xff\xda"), "SOS,", data.count(b"\xff\xd9"), "EOI")
        with Image.open(HERE / name) as im:
            im.load()


if __name__ == "__main__":
    main()
