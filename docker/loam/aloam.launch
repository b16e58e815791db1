<!-- A-LOAM's three nodes as upstream's aloam_velodyne_HDL_64.launch starts them (same
     parameters), without rviz, each line-buffered (stdbuf: their printf timings reach log.txt
     as they happen) and required (one that dies ends roslaunch, which the bridge reports). -->
<launch>
    <param name="scan_line" type="int" value="64" />
    <param name="mapping_skip_frame" type="int" value="1" />
    <param name="minimum_range" type="double" value="5" />
    <param name="mapping_line_resolution" type="double" value="0.4" />
    <param name="mapping_plane_resolution" type="double" value="0.8" />
    <node pkg="aloam_velodyne" type="ascanRegistration" name="ascanRegistration" output="screen"
          required="true" launch-prefix="stdbuf -oL -eL" />
    <node pkg="aloam_velodyne" type="alaserOdometry" name="alaserOdometry" output="screen"
          required="true" launch-prefix="stdbuf -oL -eL" />
    <node pkg="aloam_velodyne" type="alaserMapping" name="alaserMapping" output="screen"
          required="true" launch-prefix="stdbuf -oL -eL" />
</launch>
