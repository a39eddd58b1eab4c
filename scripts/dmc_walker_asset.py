"""Writes sim/assets/dmc_walker.xml from dm_control's suite/walker.xml (Apache-2.0).

dm_control's file includes three shared files (visual settings, a skybox, materials). MuJoCo from
a string cannot resolve includes, so they are written inline, without the two procedural textures
(an 800x800 skybox cube and a checker grid, some 12 MB of compiled model memory per environment):
textures only colour what a renderer draws and do not enter the dynamics, which
tests/conformance.rs checks bit for bit against dm_control itself. Run through deploy/cash fixtures.
"""
import os
import re
import sys

from dm_control.suite import common


def main(path: str) -> None:
    suite = os.path.dirname(common.__file__)
    with open(os.path.join(suite, "..", "walker.xml")) as f:
        xml = f.read()
    materials = common.ASSETS["./common/materials.xml"].decode()
    materials = re.sub(r"<!--.*?-->\s*", "", materials, flags=re.S)
    materials = re.sub(r"\s*<texture [^>]*/>", "", materials)
    materials = materials.replace(' texture="grid" texrepeat="1 1" texuniform="true"', "")
    body = re.search(r"<mujoco>\s*(.*?)\s*</mujoco>", materials, flags=re.S).group(1)
    visual = re.search(r"<mujoco>\s*(.*?)\s*</mujoco>",
                       common.ASSETS["./common/visual.xml"].decode(), flags=re.S).group(1)
    header = ("<!-- dm_control suite/walker.xml (Copyright DeepMind Technologies, Apache-2.0, see\n"
              "     LICENSE-dm_control), its common/ includes inlined without textures by\n"
              "     scripts/dmc_walker_asset.py. -->\n")
    xml = xml.replace('  <include file="./common/visual.xml"/>\n', "  " + visual + "\n")
    xml = xml.replace('  <include file="./common/skybox.xml"/>\n', "")
    xml = xml.replace('  <include file="./common/materials.xml"/>\n', "  " + body + "\n")
    assert "<include" not in xml and "texture" not in xml, xml
    with open(path, "w") as f:
        f.write(header + xml)


if __name__ == "__main__":
    main(sys.argv[1])
