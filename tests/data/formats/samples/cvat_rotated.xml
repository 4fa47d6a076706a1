<?xml version="1.0" encoding="utf-8"?>
<annotations>
  <version>1.1</version>
  <meta>
    <task>
      <id>7</id>
      <name>first frame</name>
      <size>2</size>
      <mode>annotation</mode>
      <labels>
        <label>
          <name>red box</name>
          <color>#fa3253</color>
          <type>rectangle</type>
          <attributes></attributes>
        </label>
        <label>
          <name>glue</name>
          <color>#33ddff</color>
          <type>any</type>
          <attributes></attributes>
        </label>
      </labels>
    </task>
    <dumped>2026-12-01 10:00:00.000000+00:00</dumped>
  </meta>
  <image id="0" name="frame_000000.jpg" width="80" height="60">
    <box label="red box" occluded="0" source="manual" xtl="10.00" ytl="20.00" xbr="50.00" ybr="40.00" rotation="90.00" z_order="0">
    </box>
    <box label="glue" occluded="1" source="manual" xtl="30.00" ytl="10.00" xbr="60.00" ybr="20.00" rotation="30.00" z_order="0">
      <attribute name="visibility">0.75</attribute>
    </box>
    <box label="glue" occluded="0" source="manual" xtl="5.50" ytl="44.25" xbr="25.50" ybr="54.25" z_order="0">
    </box>
    <polygon label="glue" occluded="0" source="manual" points="60.00,30.00;70.00,40.00;65.00,45.00;55.00,35.00" z_order="0">
    </polygon>
    <polyline label="glue" occluded="0" source="manual" points="1.00,1.00;5.00,5.00" z_order="0">
    </polyline>
  </image>
  <image id="1" name="frame_000001.jpg" width="80" height="60">
  </image>
</annotations>
