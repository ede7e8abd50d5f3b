"""Draw the add-on's sidebar panel's rows at full width, after a real run, for the README:

    python3.11 dev.py python tools/panel_picture.py [--out docs/panel_rows.png]

pip's bpy has no window manager, so nothing can be screenshotted there (tools/panel_screenshot.py
takes a real one from a desktop Blender under Xvfb, whose sidebar cuts long texts short). Each panel's own
``draw()`` runs against a recording layout, on a scene that has just been reconstructed with
the add-on's operator (the Suzanne sample scene, 16 Cycles renders, Space Carving at 96^3, 20k
faces, a 1k texture); every row it records (property with its UI name and current value, operator with its
label, label, box) is then drawn with Pillow in the colours of Blender's default theme. The
rows, their order, texts and values are the panel's; the look is an approximation.
"""

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "native")]

import bpy  # noqa: E402
from PIL import Image, ImageDraw, ImageFont  # noqa: E402

import addon  # noqa: E402
from addon import panels  # noqa: E402
from sample_scenes import scenes  # noqa: E402

WIDTH, ROW, PAD = 460, 24, 10
BACK, HEADER, WIDGET, BUTTON, BOX, TEXT, DIM = (
    (48, 48, 48), (61, 61, 61), (29, 29, 29), (84, 84, 84), (40, 40, 40), (230, 230, 230), (160, 160, 160))


class Recorder:
    """A layout that keeps what a panel's draw() puts in it, as (kind, ...) rows."""

    use_property_split = False

    def __init__(self):
        self.rows = []

    def prop(self, data, name, text=None, **_):
        self.rows.append(("prop", data, name, text))

    def operator(self, idname, text=None, **_):
        self.rows.append(("operator", idname, text))
        return SimpleNamespace()

    def label(self, *, text="", **_):
        self.rows.append(("label", text))

    def progress(self, *, text="", **_):
        self.rows.append(("label", text))

    def row(self, **_):
        child = Recorder()
        self.rows.append(("row", child))
        return child

    def box(self):
        child = Recorder()
        self.rows.append(("box", child))
        return child


def _value(data, name) -> tuple[str, str]:
    """A property's UI name and its value as the panel shows it."""
    rna = data.bl_rna.properties[name]
    value = getattr(data, name)
    if rna.type == "ENUM":
        shown = next((i.name for i in rna.enum_items if i.identifier == value), str(value))
    elif rna.type == "BOOLEAN":
        shown = "[x]" if value else "[ ]"
    elif rna.type == "FLOAT":
        shown = f"{value:.3g}"
    elif rna.type == "POINTER":
        shown = value.name if value is not None else ""
    else:
        shown = str(value)
    return rna.name, shown


def _operator_label(idname: str) -> str:
    group, name = idname.split(".")
    return getattr(getattr(bpy.ops, group), name).get_rna_type().name


class Painter:
    def __init__(self, height: int):
        self.image = Image.new("RGB", (WIDTH, height), BACK)
        self.draw = ImageDraw.Draw(self.image)
        self.font = ImageFont.load_default(size=13)
        self.y = PAD

    def text(self, x, y, s, fill=TEXT, anchor="lm"):
        self.draw.text((x, y), s, font=self.font, fill=fill, anchor=anchor)

    def header(self, title: str):
        self.draw.rectangle((0, self.y, WIDTH, self.y + ROW), fill=HEADER)
        self.text(PAD, self.y + ROW // 2, "v  " + title)
        self.y += ROW + 6

    def rows(self, rows, x0=PAD, x1=WIDTH - PAD):
        for row in rows:
            self.row(row, x0, x1)

    def row(self, row, x0, x1):
        kind = row[0]
        mid = self.y + ROW // 2 - 1
        if kind == "prop":
            name, shown = _value(row[1], row[2])
            split = x0 + int(0.4 * (x1 - x0))
            self.text(split - 8, mid, row[3] if row[3] is not None else name, DIM, "rm")
            self.draw.rounded_rectangle((split, self.y + 1, x1, self.y + ROW - 3), 4, fill=WIDGET)
            self.text(split + 8, mid, shown)
        elif kind == "operator":
            label = row[2] if row[2] is not None else _operator_label(row[1])
            self.draw.rounded_rectangle((x0, self.y + 1, x1, self.y + ROW - 3), 4, fill=BUTTON)
            if label:
                self.text((x0 + x1) // 2, mid, label, anchor="mm")
            else:  # an icon-only button: a square for its icon
                c = (x0 + x1) // 2
                self.draw.rectangle((c - 5, mid - 5, c + 5, mid + 5), outline=TEXT)
        elif kind == "label":
            self.text(x0 + 4, mid, row[1])
        elif kind == "box":
            top = self.y
            self.y += 4
            self.rows(row[1].rows, x0 + 6, x1 - 6)
            self.draw.rounded_rectangle((x0, top, x1, self.y + 2), 5, outline=BOX, width=2)
            self.y += 6
            return
        elif kind == "row":
            # Icon-only buttons take a square; the other cells share the rest.
            cells = row[1].rows
            icons = [c[0] == "operator" and c[2] == "" for c in cells]
            share = (x1 - x0 - 4 * (len(cells) - 1) - ROW * sum(icons)) / max(len(cells) - sum(icons), 1)
            top, x = self.y, float(x0)
            for cell, icon in zip(cells, icons):
                self.y = top
                width = ROW if icon else share
                self.row(cell, int(x), int(x + width))
                x += width + 4
            self.y = top
        self.y += ROW


def reconstruct_sample():
    """The run both panel pictures show (here and tools/panel_screenshot.py): the Suzanne sample
    scene's 16 Cycles renders, Space Carving at 96^3, 20k faces, a 1k texture, by the operator."""
    scene = scenes.build("suzanne", cameras=16, size=(240, 180), samples=8)
    s = scene.volrecon
    s.method, s.resolution, s.faces, s.texture = "space_carving", 96, 20000, "1024"
    if bpy.ops.volrecon.reconstruct() != {"FINISHED"}:
        raise SystemExit("the reconstruction did not finish")
    return scene


def _count(rows) -> int:
    return sum(_count(r[1].rows) + 1 if r[0] == "box" else 1 for r in rows)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--out", default=str(ROOT / "docs" / "panel_rows.png"))
    args = p.parse_args()
    addon.register()
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = reconstruct_sample()
    s = scene.volrecon
    context = SimpleNamespace(scene=scene)
    drawn = []
    for panel in panels.CLASSES:
        if hasattr(panel, "poll") and not panel.poll(context):
            continue
        layout = Recorder()
        panel.draw(SimpleNamespace(layout=layout), context)
        drawn.append((panel.bl_label, layout.rows))
    painter = Painter(PAD * 2 + sum((ROW + 6) + (_count(rows) + 1) * ROW for _, rows in drawn))
    for title, rows in drawn:
        painter.header(title)
        painter.rows(rows)
        painter.y += 6
    painter.image.crop((0, 0, WIDTH, painter.y + PAD)).save(args.out)
    print(f"{args.out}: {len(drawn)} panels drawn after a {s.resolution}^3 run of {s.method}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
