"""Parameters XML: the skeleton, 6DOF names and rate, read back and from QTM's layout."""

from __future__ import annotations

import numpy as np
import pytest
from qualisys_testing import toy_skeleton

from mocapbench.adapters.mocap.qualisys.parameters import (
    QtmParametersError,
    SkeletonDefinition,
    parameters_xml,
    parse_parameters,
)

# QTM's hierarchical layout (protocol >= 1.21), with the elements QTM sends that we ignore
QTM_STYLE = """<QTM_Parameters_Ver_1.25>
  <General><Frequency>150</Frequency><Capture_Time>10.0</Capture_Time></General>
  <The_6D>
    <Body><Name> Pelvis </Name><Enabled>true</Enabled><Color R="0" G="255" B="0"/>
      <Points><Point X="1" Y="2" Z="3" Virtual="0" PhysicalId="0" Name="p1"/></Points></Body>
    <Body><Name>Head</Name><Enabled>false</Enabled></Body>
  </The_6D>
  <Skeletons>
    <Skeleton Name="subject_a">
      <Solver>Global Optimization</Solver>
      <Scale>1.000000</Scale>
      <Segments>
        <Segment Name="Hips" ID="1">
          <Solver>Global Optimization</Solver>
          <Transform><Position X="0" Y="0" Z="0"/><Rotation X="0" Y="0" Z="0" W="1"/></Transform>
          <DefaultTransform>
            <Position X="0.000000" Y="0.000000" Z="940.500000"/>
            <Rotation X="0.000000" Y="0.000000" Z="0.000000" W="1.000000"/>
          </DefaultTransform>
          <DegreesOfFreedom><RotationX><Constraint LowerBound="-1" UpperBound="1"/></RotationX>
          </DegreesOfFreedom>
          <Endpoint X="0" Y="0" Z="0"/>
          <Markers><Marker Name="LASI"><Position X="1" Y="2" Z="3"/><Weight>1</Weight></Marker>
          </Markers>
          <RigidBodies/>
          <Segment Name="Spine" ID="2">
            <DefaultTransform><Position X="0" Y="-10" Z="100"/>
              <Rotation X="0" Y="0" Z="0.7071068" W="0.7071068"/></DefaultTransform>
            <Segment Name="Head" ID="5">
              <Transform><Position X="0" Y="0" Z="500"/></Transform>
            </Segment>
          </Segment>
          <Segment Name="LeftUpLeg" ID="3">
            <DefaultTransform><Position X="90" Y="0" Z="-50"/></DefaultTransform>
          </Segment>
        </Segment>
      </Segments>
    </Skeleton>
    <Skeleton Name="subject_b"><Segments><Segment Name="Root" ID="1"/></Segments></Skeleton>
  </Skeletons>
</QTM_Parameters_Ver_1.25>"""


def test_reads_qtm_style_parameters():
    parameters = parse_parameters(QTM_STYLE)
    assert parameters.frequency_hz == 150.0
    assert parameters.body_names == ("Pelvis", "Head")
    assert [s.name for s in parameters.skeletons] == ["subject_a", "subject_b"]
    definition = parameters.skeleton()
    assert [(s.name, s.id, s.parent_id) for s in definition.segments] == [
        ("Hips", 1, None),
        ("Spine", 2, 1),
        ("Head", 5, 2),
        ("LeftUpLeg", 3, 1),
    ]
    spine = definition.segments[1]
    assert spine.rotation == pytest.approx((0, 0, 0.7071068, 0.7071068))
    skeleton = definition.to_skeleton()
    assert skeleton.names == ("Hips", "Spine", "Head", "LeftUpLeg")
    assert skeleton.parents == (-1, 0, 1, 0)
    np.testing.assert_allclose(skeleton.offsets[0], [0, 0, 0.9405])
    np.testing.assert_allclose(skeleton.offsets[2], [0, 0, 0.5])  # from Transform
    assert parameters.skeleton("subject_b").segments[0].position_mm == (0.0, 0.0, 0.0)


def test_our_document_reads_back_as_the_same_skeleton():
    skeleton = toy_skeleton()
    definition = SkeletonDefinition.from_skeleton("walker", skeleton)
    xml = parameters_xml(frequency_hz=200, body_names=skeleton.names, skeletons=[definition])
    parameters = parse_parameters(xml)
    assert parameters.frequency_hz == 200
    assert parameters.body_names == skeleton.names
    back = parameters.skeleton("walker").to_skeleton()
    assert back.same_structure(skeleton)
    np.testing.assert_allclose(back.offsets, skeleton.offsets, atol=1e-9)


def test_sections_limit_the_document():
    definition = SkeletonDefinition.from_skeleton("walker", toy_skeleton())
    xml = parameters_xml(
        frequency_hz=100, body_names=["a"], skeletons=[definition], sections=["6d"]
    )
    parameters = parse_parameters(xml)
    assert parameters.body_names == ("a",)
    assert parameters.frequency_hz is None and parameters.skeletons == ()


def test_lab_frame_rest_positions_add_up_along_the_chain():
    definition = SkeletonDefinition.from_skeleton("walker", toy_skeleton()).in_lab_frame()
    by_name = {s.name: s.position_mm for s in definition.segments}
    assert by_name["LeftLeg"] == pytest.approx((90.0, 0.0, 950.0 - 50.0 - 420.0))


@pytest.mark.parametrize(
    ("document", "cause"),
    [
        ("<QTM_Parameters_Ver_1.25><Skeletons>", "not XML"),
        (
            '<P><Skeletons><Skeleton Name="s"><Segments><Segment Name="a" ID="1"/>'
            '<Segment Name="b" ID="2"/></Segments></Skeleton></Skeletons></P>',
            "2 root segments",
        ),
        (
            '<P><Skeletons><Skeleton Name="s"><Segments><Segment Name="a" ID="x"/>'
            "</Segments></Skeleton></Skeletons></P>",
            "ID 'x' is not an integer",
        ),
        (
            '<P><Skeletons><Skeleton Name="s"><Segments><Segment Name="a" ID="1">'
            '<Segment Name="b" ID="1"/></Segment></Segments></Skeleton></Skeletons></P>',
            "duplicate segment IDs",
        ),
        (
            '<P><Skeletons><Skeleton Name="s"><Segments><Segment Name="a" ID="1">'
            '<DefaultTransform><Position X="1" Y="two" Z="3"/></DefaultTransform>'
            "</Segment></Segments></Skeleton></Skeletons></P>",
            "Y='two' is not a number",
        ),
        ("<P><General><Frequency>fast</Frequency></General></P>", "Frequency"),
    ],
)
def test_malformed_parameters_name_the_cause(document, cause):
    with pytest.raises(QtmParametersError, match=cause):
        parse_parameters(document)


def test_asking_for_a_missing_skeleton_lists_the_ones_there():
    parameters = parse_parameters(QTM_STYLE)
    with pytest.raises(
        QtmParametersError, match="no skeleton 'x'; it has 'subject_a', 'subject_b'"
    ):
        parameters.skeleton("x")
    with pytest.raises(QtmParametersError, match="describes no skeleton"):
        parse_parameters("<P/>").skeleton()
